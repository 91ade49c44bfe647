"""Atomic writes: a reader never sees half a file, a failed write leaves the old one intact."""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from pathlib import Path


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda p: Path(p).write_text(text))


def atomic_write(path: str | Path, writer) -> None:
    """Write via a temporary file in the same folder and rename, so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with interrupts_held():
            writer(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def interrupts_held():
    """Hold Ctrl-C (SIGINT) off while the block runs, then raise the KeyboardInterrupt it brought, if any.

    A SIGINT that lands inside a C library's write (HDF5 under netCDF4) can leave the process hung; blocked, it
    waits until the library has returned, and the caller's cleanup then removes the temporary file. Only in the
    main thread, where Python handles signals; elsewhere (or without pthread_sigmask) the block just runs.
    """
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        pending = signal.SIGINT in signal.sigpending()
        if pending:
            signal.sigwait({signal.SIGINT})  # consume it here, so it is raised once, now
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        handler = signal.getsignal(signal.SIGINT)
        if pending and callable(handler):
            handler(signal.SIGINT, None)  # Python's default raises KeyboardInterrupt


def write_problem(folder: str | Path) -> str | None:
    """Why no file can be created in ``folder`` (the system's reason), or None if one can: tried, not guessed
    from permission bits (root, ACLs, read-only file systems, /proc)."""
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".sosmc-probe-"):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)
