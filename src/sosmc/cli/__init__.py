"""The ``sosmc`` command line: the typer app (:mod:`.app`) and one module per command group.

Importing this package imports the command modules, which register their commands on the app
(``@app.command()``); nothing else in sosmc imports cli/ (it is the leaf). The console script
``sosmc`` is :func:`main`.
"""

import sys

from .._jax import enable_compilation_cache, plugin_errors_in_one_line
from ..errors import SosmcError
# each registers its commands on app, in this order (the order of `sosmc --help`)
from . import run, montecarlo, energy, optimal, frontier, tune  # noqa: F401
from .app import PROCESS, app, at_exit_ignore_ctrl_c, err_console, interrupted

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point."""
    enable_compilation_cache()
    plugin_errors_in_one_line()
    PROCESS["console_script"] = True
    try:
        app()
    except SosmcError as exc:  # errors raised while typer parses
        err_console.print(f"error: {exc}", markup=False, highlight=False)
        sys.exit(2)
    except KeyboardInterrupt:  # a Ctrl-C while typer parses, outside any command
        interrupted()
    finally:
        at_exit_ignore_ctrl_c()
