"""The command-line reference of docs/cli.md, generated from the typer app so that it cannot drift.

Used two ways:

- as a MkDocs hook (``hooks:`` in mkdocs.yml): ``on_page_markdown`` replaces the marker
  ``<!-- sosmc-cli-reference -->`` in cli.md by the reference, at every ``mkdocs build``;
- as a script: ``python docs/gen_cli.py`` prints the same Markdown.

It walks ``sosmc.cli.app`` through ``typer.main.get_command`` and reads each command's and each
parameter's own attributes (name, flags, type, default, help), so it works whether typer brings
its own copy of click or uses the installed one.
"""

from __future__ import annotations

import sys
from pathlib import Path

MARKER = "<!-- sosmc-cli-reference -->"


def _import_app():
    try:
        from sosmc.cli import app
    except ImportError:  # a source checkout that is not installed: use src/
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
        from sosmc.cli import app
    return app


def _commands(cmd, ctx, path):
    """(path, command, context) for the command and every sub-command, depth first, in registration order."""
    yield path, cmd, ctx
    for name, sub in getattr(cmd, "commands", {}).items():
        sub_ctx = sub.context_class(sub, info_name=name, parent=ctx)
        yield from _commands(sub, sub_ctx, path + [name])


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ").strip()


def parameters(cmd, ctx):
    """(kind, name, label, description) of each parameter of ``cmd``, ``--help`` included.

    ``label`` and ``description`` are the parameter's own help record, the two columns that
    ``sosmc CMD --help`` prints (flags with their metavar or ``--x / --no-x``; the help text with
    its default and "required")."""
    rows = []
    for p in cmd.get_params(ctx):
        record = p.get_help_record(ctx)
        if record is None:  # a hidden parameter
            continue
        kind = getattr(p, "param_type_name", "option")
        rows.append((kind, p.name, record[0], record[1]))
    return rows


def reference_markdown() -> str:
    """The Markdown reference of every command, argument and option of ``sosmc``."""
    import typer.main

    app = _import_app()
    root = typer.main.get_command(app)
    root_ctx = root.context_class(root, info_name="sosmc")
    out = []
    for path, cmd, ctx in _commands(root, root_ctx, ["sosmc"]):
        title = " ".join(path)
        out.append(f"## `{title}`\n")
        usage = cmd.collect_usage_pieces(ctx)
        out.append("```text\n" + " ".join([title, *usage]) + "\n```\n")
        if cmd.help:
            out.append(cmd.help.strip() + "\n")
        for kind, heading in (("argument", "argument"), ("option", "option")):
            rows = [r for r in parameters(cmd, ctx) if r[0] == kind]
            if not rows:
                continue
            out.append(f"| {heading} | description |")
            out.append("|---|---|")
            for _, _, label, description in rows:
                out.append(f"| `{_cell(label)}` | {_cell(description)} |")
            out.append("")
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:  # MkDocs hook
    if MARKER in markdown:
        return markdown.replace(MARKER, reference_markdown())
    return markdown


if __name__ == "__main__":
    print(reference_markdown())
