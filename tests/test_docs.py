"""The documentation ships with the project: no file points outside it, every CLI option is explained,
the CLI reference is generated from the program, and the MkDocs site builds without a warning."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

import sosmc
from sosmc.cli import app

ROOT = Path(__file__).resolve().parents[1]
CHECKED = ("src/", "docs/", "tests/", "benchmarks/", "README.md", "BENCHMARKS.md", "mkdocs.yml")
# built from pieces so that this file does not itself contain them
FORBIDDEN = ("../" + "shared", "SPEC" + ".md", "SPEC" + " §")


def _tracked_files():
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the tracked files are unknown")
    return [ROOT / f for f in out.splitlines() if f.startswith(CHECKED)]


def _commands():
    """(path, command, context) of the root command and every sub-command."""
    root = typer.main.get_command(app)
    stack = [(["sosmc"], root, root.context_class(root, info_name="sosmc"))]
    while stack:
        path, cmd, ctx = stack.pop(0)
        yield path, cmd, ctx
        for name, sub in getattr(cmd, "commands", {}).items():
            stack.append((path + [name], sub, sub.context_class(sub, info_name=name, parent=ctx)))


def _gen_cli():
    spec = importlib.util.spec_from_file_location("gen_cli", ROOT / "docs" / "gen_cli.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_no_file_cites_outside_the_project():
    files = _tracked_files()
    assert any(f.name == "model.md" for f in files), "docs/ is not tracked"
    hits = []
    for f in files:
        data = f.read_bytes()
        if b"\0" in data:  # binary
            continue
        text = data.decode("utf-8", errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            hits += [f"{f.relative_to(ROOT)}:{n}: {line.strip()}" for s in FORBIDDEN if s in line]
    assert not hits, "files cite documents outside the project:\n" + "\n".join(hits)


def test_every_command_argument_and_option_has_help():
    missing = []
    n = 0
    for path, cmd, ctx in _commands():
        assert (cmd.help or "").strip(), f"'{' '.join(path)}' has no description"
        for p in cmd.get_params(ctx):
            n += 1
            if not (getattr(p, "help", None) or "").strip():
                missing.append(f"{' '.join(path)}: {p.name} {list(p.opts)}")
    assert n > 40  # the walk saw the whole tree (7 commands, ~50 parameters)
    assert not missing, "parameters without help text:\n" + "\n".join(missing)


def test_version_prints_the_package_version():
    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0, res.output
    assert res.output.strip() == f"sosmc {sosmc.__version__}"


@pytest.mark.parametrize("module", ["sosmc", "sosmc.cli"])
def test_python_dash_m_runs_the_command(module):
    """``python -m sosmc`` ended in "No module named sosmc.__main__"."""
    src = str(Path(sosmc.__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, env=env,
                       timeout=120)
    assert (p.returncode, p.stdout.strip(), p.stderr) == (0, f"sosmc {sosmc.__version__}", "")


def test_help_output_has_no_type_tags_on_flags():
    runner = CliRunner()
    for path, cmd, ctx in _commands():
        res = runner.invoke(app, path[1:] + ["--help"], terminal_width=120)
        assert res.exit_code == 0, (path, res.output)
        assert "Usage:" in res.output
        assert "<bool>" not in res.output, f"'{' '.join(path)} --help' shows a <bool> tag:\n{res.output}"
        for p in cmd.get_params(ctx):
            for opt in list(p.opts) + list(getattr(p, "secondary_opts", [])):
                if opt.startswith("-"):
                    assert opt in res.output, (path, opt)


def test_cli_reference_lists_every_command_and_option():
    md = _gen_cli().reference_markdown()
    for path, cmd, ctx in _commands():
        title = " ".join(path)
        assert f"## `{title}`" in md, title
        section = md.split(f"## `{title}`", 1)[1].split("\n## ", 1)[0]
        for p in cmd.get_params(ctx):
            for opt in list(p.opts) + list(getattr(p, "secondary_opts", [])):
                assert opt in section, f"{title}: {opt} missing from the CLI reference"
            if (p.help or "").strip():
                assert p.help.split()[0].replace("|", "\\|") in section, (title, p.name)
    assert "<bool>" not in md
    assert "<!-- sosmc-cli-reference -->" in (ROOT / "docs" / "cli.md").read_text()


def test_mkdocs_build_strict(tmp_path):
    if importlib.util.find_spec("mkdocs") is None or importlib.util.find_spec("mkdocstrings") is None:
        pytest.skip("mkdocs / mkdocstrings not installed (pip install '.[docs]'); CI builds the docs separately")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    exe = shutil.which("mkdocs", path=str(Path(sys.executable).parent)) or shutil.which("mkdocs")
    cmd = [exe] if exe else [sys.executable, "-m", "mkdocs"]
    res = subprocess.run(cmd + ["build", "--strict", "-d", str(tmp_path / "site")], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "WARNING" not in res.stderr, res.stderr
    html = (tmp_path / "site" / "cli" / "index.html").read_text()
    assert "--numerics" in html and "sosmc-cli-reference" not in html  # the hook filled the reference in


def test_docs_hold_no_control_characters():
    """A LaTeX backslash written in a non-raw string (\\beta, \\theta, \\rho) turns into a control
    character that breaks the page: no docs page may hold one."""
    for page in sorted((ROOT / "docs").glob("*.md")):
        text = page.read_bytes()
        bad = sorted({c for c in text if c < 32 and c != 10})
        assert not bad, f"{page.name} holds control characters {bad}"
