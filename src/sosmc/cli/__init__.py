"""The ``sosmc`` command line: the typer app (:mod:`.app`) and one module per command group.

Importing this package imports the command modules, which register their commands on the app
(``@app.command()``); nothing else in sosmc imports cli/ (it is the leaf). The console script
``sosmc`` is :func:`main`.
"""

import sys

from .. import _console
from .._jax import enable_compilation_cache, plugin_errors_in_one_line
from ..errors import SosmcError
# each registers its commands on app, in this order (the order of `sosmc --help`)
from . import run, montecarlo, energy, optimal, frontier, tune  # noqa: F401
from .app import PROCESS, app, at_exit_ignore_ctrl_c, err_console, interrupted, catch_ignored_ctrl_c

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point.

    Click runs outside its standalone mode, so that a usage error (an unknown command or option, a value of the
    wrong type or out of range, a missing argument) is one line naming it and the command's --help, exit status
    2, like every other error; ``sosmc`` alone still prints the help. A Ctrl-C while the package imported
    (held by :mod:`sosmc._console`) ends here, before any work, in the same one line as any other."""
    catch_ignored_ctrl_c()
    if _console.release():
        interrupted()
    enable_compilation_cache()
    plugin_errors_in_one_line()
    PROCESS["console_script"] = True
    try:
        status = app(standalone_mode=False)
    except SosmcError as exc:  # errors raised while typer parses
        err_console.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:  # a Ctrl-C while typer parses, outside any command
        interrupted()
    except Exception as exc:
        kind = {c.__name__ for c in type(exc).__mro__}  # click's classes, or typer's own copy of click's
        if "Abort" in kind:  # click's form of a Ctrl-C while it parses
            interrupted()
        if "NoArgsIsHelpError" in kind:
            exc.show()
            sys.exit(exc.exit_code)
        if "ClickException" not in kind:
            raise
        ctx = getattr(exc, "ctx", None)
        if ctx is not None:
            where = ctx.command_path
        else:  # an option's missing value, found before the command's context exists: the command named
            words = [a for a in sys.argv[1:] if not a.startswith("-")]
            import typer.main

            where = f"sosmc {words[0]}" if words and words[0] in typer.main.get_command(app).commands else "sosmc"
        hint = f" (see '{where} --help')" if "UsageError" in kind else ""
        err_console.print(f"error: {exc.format_message()}{hint}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    finally:
        at_exit_ignore_ctrl_c()
    sys.exit(status if isinstance(status, int) else 0)
