"""The typer app of the ``sosmc`` command line, its consoles and its error handling.

The commands live one module per group (:mod:`.run`, :mod:`.montecarlo`, :mod:`.optimal`,
:mod:`.frontier`, :mod:`.tune`) and register on :data:`app` when :mod:`sosmc.cli` imports them.
Every user error (``SosmcError``) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import functools

from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from .._version import __version__
from ..errors import SosmcError

DOCS = "docs/ in the source tree (build with 'mkdocs build' or browse with 'mkdocs serve'); cli.md lists every option"

# rich_markup_mode=None: click's plain help layout. Typer's rich panels print a type tag such as
# "<bool>" beside every flag, although a flag takes no value; the plain layout shows "--flag / --no-flag".
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Simulate the AUV-150 (or your vehicle) and compare SMC with the energy sub-optimal SOSMC. "
         f"Documentation: {DOCS}.",
)
console = Console()
err_console = Console(stderr=True)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"sosmc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(None, "--version", callback=_print_version, is_eager=True,
                                           help="print the version ('sosmc X.Y.Z') and exit"),
) -> None:
    """Simulate the AUV-150 (or your vehicle) and compare SMC with the energy sub-optimal SOSMC."""


def fail(message: str) -> None:
    """Print a one-line error and exit with status 2."""
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def user_errors(fn):
    """Turn SosmcError (and a Ctrl-C) into a one-line message and exit status 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SosmcError as exc:
            fail(str(exc))
        except OSError as exc:
            where = f" '{exc.filename}'" if getattr(exc, "filename", None) else ""
            fail(f"cannot write or read{where}: {exc.strerror or exc}; check the path and its permissions")
        except KeyboardInterrupt:
            fail("interrupted; outputs already written are complete, nothing was left half-written")

    return wrapper


def metrics_table(title: str, columns: dict[str, dict]) -> Table:
    from ..sim.metrics import METRICS

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("unit")
    for name in columns:
        table.add_column(name, justify="right")
    for key, (unit, _) in METRICS.items():
        table.add_row(key, unit, *(f"{m[key]:.5g}" for m in columns.values()))
    return table


if __name__ == "__main__":  # python -m sosmc.cli.app, as before: the app with every command
    from . import main

    main()
