"""The ``sosmc`` console script's first second: a Ctrl-C while the package imports is held, not raised.

Raised there, it ended in a traceback, or in an ImportError from the extension it interrupted; and where it
landed in a callback whose exceptions Python ignores (JAX's ``gc`` callback), it was lost: the run went on and
exited 0. The package imports this module first. It holds SIGINT only in the console script
(``sys.argv[0]`` is ``.../sosmc``), in the main thread, and only where SIGINT has Python's own handler;
:func:`release`, the first thing ``sosmc.cli.main`` does, gives it back and says whether one came (the command
then ends with its one line, status 2).
"""

import os
import signal
import sys
import threading

_held: list[int] = []


def _hold(signum, _frame) -> None:
    _held.append(signum)


def _console_script() -> bool:
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name in ("sosmc", "sosmc.exe", "sosmc-script.py")


if (_console_script() and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
    signal.signal(signal.SIGINT, _hold)


def release() -> bool:
    """SIGINT back to Python's handler, where it was held here; whether a Ctrl-C came while it was held."""
    if signal.getsignal(signal.SIGINT) is _hold:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    return bool(_held)
