"""The typer app of the ``sosmc`` command line, its consoles and its error handling.

The commands live one module per group (:mod:`.run`, :mod:`.montecarlo`, :mod:`.optimal`,
:mod:`.frontier`, :mod:`.tune`) and register on :data:`app` when :mod:`sosmc.cli` imports them.
Every user error (``SosmcError``) becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import functools
import os
import signal
import sys

from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from .._version import __version__
from ..errors import SosmcError, interrupted_in_callback, out_of_memory
from ..io.files import check_links, output_file_ok, write_problem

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
# the width of the lines printed where the output is not a terminal (a pipe, a file)
PIPED_WIDTH = 10_000


class _Console(Console):
    """Rich's console, except where its output is not a terminal: there rich wrapped every line at 80 columns, so
    a one-line result (or a table too wide for 80 columns) arrived broken across lines in a pipe or a file. Not
    on a terminal its lines are as wide as their text (up to :data:`PIPED_WIDTH`); a terminal, or an explicit
    width (``COLUMNS``), is rich's own."""

    @property
    def size(self):
        size = super().size
        if self._width is None and not self.is_terminal:
            return size._replace(width=PIPED_WIDTH)
        return size

    @size.setter
    def size(self, new_size) -> None:
        Console.size.fset(self, new_size)


console = _Console()
err_console = _Console(stderr=True)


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


INTERRUPTED = "interrupted; outputs already written are complete, nothing was left half-written"


def interrupted() -> None:
    """Ctrl-C: print the one line and end the process now, with status 2.

    A KeyboardInterrupt reaches Python while XLA still works in its own threads: jaxlib's compile
    and its device-to-host copy poll for signals and return early, leaving the compilation (or the
    computation) running in XLA's thread pool. A normal interpreter exit then tears down the
    modules, JAX's backends and C++ statics under those threads, which segfaulted (rc -11, after
    the line was printed) or waited for the abandoned run to end. Every ``finally``/``with`` block
    (atomic writes delete their temporary file, progress bars stop, a Dask cluster closes) has run
    by the time the exception reaches here, so the process ends with ``os._exit``: no teardown
    left to race with XLA's threads.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not interrupt the exit itself
    try:
        then = f"; {PROCESS['on_interrupt']}" if PROCESS.get("on_interrupt") else ""
        err_console.print(f"error: {INTERRUPTED}{then}", markup=False, highlight=False, soft_wrap=True)
    finally:
        mp = sys.modules.get("multiprocessing")
        if mp is not None:  # what multiprocessing's exit handler would do for its worker processes
            for child in mp.active_children():
                child.terminate()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(2)


def _unraisable(hook):
    """A Ctrl-C that lands in a callback whose exceptions Python ignores (JAX's ``gc`` callback) is not lost:
    instead of an "Exception ignored in ..." traceback, the interrupt is raised again in the main program."""

    def unraisable(info):
        if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
            import _thread

            # from another thread, so the interrupt lands after this hook (where it would be ignored again)
            _thread.start_new_thread(_thread.interrupt_main, ())
            return
        hook(info)

    unraisable.sosmc = True
    return unraisable


def catch_ignored_ctrl_c() -> None:
    """Install :func:`_unraisable` as Python's hook for exceptions it would ignore (once per process)."""
    if not getattr(sys.unraisablehook, "sosmc", False):
        sys.unraisablehook = _unraisable(sys.unraisablehook)


def user_errors(fn):
    """Turn SosmcError (and a Ctrl-C) into a one-line message and exit status 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        catch_ignored_ctrl_c()
        PROCESS["depth"] += 1
        try:
            return fn(*args, **kwargs)
        except SosmcError as exc:
            fail(str(exc))
        except OSError as exc:
            where = f" '{exc.filename}'" if getattr(exc, "filename", None) else ""
            fail(f"cannot write or read{where}: {exc.strerror or exc}; check the path and its permissions")
        except KeyboardInterrupt:
            interrupted()
        except Exception as exc:
            if interrupted_in_callback(exc):
                interrupted()
            if not out_of_memory(exc):
                raise
            fail("the computation ran out of memory; ask for less at once: a shorter --t-final or a larger --dt "
                 "(a study: a smaller --chunk-size)")
        finally:
            PROCESS["depth"] -= 1
            if not PROCESS["depth"]:  # the outermost command is over
                PROCESS["on_interrupt"] = None
                if PROCESS["console_script"]:
                    at_exit_ignore_ctrl_c()

    return wrapper


# console_script: set by sosmc.cli.main (this process is the ``sosmc`` command); depth: commands running;
# on_interrupt: what a command's Ctrl-C line adds as the next step (a study: --resume)
PROCESS = {"console_script": False, "depth": 0, "on_interrupt": None}


def at_exit_ignore_ctrl_c() -> None:
    """The command's work is over (its outputs written, its line printed): a Ctrl-C from now on is ignored.

    Python hands SIGINT back to its default action late in the interpreter's exit, so a Ctrl-C landing there
    killed the finished process (status -2, no message) after it had written everything."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def check_output_file(path, option: str = "--out") -> None:
    """Before any work: ``path`` is not a folder, its folder exists and can be written in."""
    output_file_ok(path, option)


def check_output_folder(path, option: str = "--out") -> None:
    """Before any work: ``path`` is a folder (or can be made one) that can be written in."""
    from pathlib import Path

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise SosmcError(f"{option} '{path}' exists and is not a folder; choose another {option}")
    check_links(path, option)
    existing = path.resolve()
    while not existing.exists():  # the nearest folder that exists must let us create the rest
        existing = existing.parent
    if not existing.is_dir():
        raise SosmcError(f"{option} '{path}': '{existing}' is a file, so the folder cannot be made")
    if write_problem(existing):
        raise SosmcError(f"{option} '{path}': cannot write in '{existing}'; choose another folder or fix "
                         "its permissions")


def metrics_table(title: str, columns: dict[str, dict]) -> Table:
    from ..sim.metrics import ENERGY_METRICS, METRICS

    table = Table(title=title)
    table.add_column("metric")
    table.add_column("unit")
    for name in columns:
        table.add_column(name, justify="right")
    for key, (unit, _) in {**METRICS, **ENERGY_METRICS}.items():
        if all(key in m for m in columns.values()):
            table.add_row(key, unit, *(f"{m[key]:.5g}" for m in columns.values()))
    return table


if __name__ == "__main__":  # python -m sosmc.cli.app, as before: the app with every command
    from . import main

    main()
