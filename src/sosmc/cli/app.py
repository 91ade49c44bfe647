"""The typer app of the ``sosmc`` command line, its consoles and its error handling.

The commands live one module per group (:mod:`.run`, :mod:`.montecarlo`, :mod:`.optimal`,
:mod:`.frontier`, :mod:`.tune`) and register on :data:`app` when :mod:`sosmc.cli` imports them.
Every user error (``SosmcError``) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import functools

import typer
from rich.console import Console
from rich.table import Table

from ..errors import SosmcError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Simulate the AUV-150 (or your vehicle) and compare SMC with the energy sub-optimal SOSMC.",
)
console = Console()
err_console = Console(stderr=True)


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
