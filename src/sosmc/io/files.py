"""Atomic writes: a reader never sees half a file, a failed write leaves the old one intact."""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from pathlib import Path

from ..errors import ConfigError, SosmcError


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write(path, lambda p: Path(p).write_text(text))


def json_text(obj) -> str:
    """``obj`` as strict JSON text (indented, a final newline): NumPy scalars as numbers, and NaN or infinite
    numbers (an n/a) as null, since JSON has no NaN and strict parsers reject Python's bare ``NaN``."""
    import json
    import math

    import numpy as np

    def clean(o):
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.generic, float)) and not isinstance(o, (bool, np.bool_)):
            o = o.item() if isinstance(o, np.generic) else o
            return None if isinstance(o, float) and not math.isfinite(o) else o
        return o

    return json.dumps(clean(obj), indent=2, allow_nan=False) + "\n"


def atomic_write(path: str | Path, writer) -> None:
    """Write via a temporary file in the same folder and rename, so a reader never sees half a file. A symbolic
    link is written through: the file it points to is replaced, the link kept; its folder must exist (as for
    ``open``), where the folders of a plain path are made."""
    path = Path(path)
    if path.is_symlink():
        path = resolved(path)
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # name the file the user asked for, not the temporary one
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    os.close(fd)
    try:
        with interrupts_held():
            writer(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
        try:
            os.replace(tmp, path)
        except OSError as exc:  # name the file the user asked for, not the temporary one
            raise OSError(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def interrupts_held():
    """Hold Ctrl-C (SIGINT) off while the block runs, then raise the KeyboardInterrupt it brought, if any.

    A KeyboardInterrupt raised inside a C library's write (HDF5 under netCDF4, through its Python callbacks)
    can leave a lock held and the process hung. While the block runs, Python's SIGINT handler only records the
    signal (its handlers run in the main thread, between bytecodes, so a thread mask would not do); afterwards
    the previous handler gets it, and the caller's cleanup removes the temporary file. In the main thread and
    with a Python handler installed only (an ignored SIGINT stays ignored).
    """
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or not callable(previous):
        yield
        return
    caught = []
    signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            previous(signal.SIGINT, None)  # Python's default raises KeyboardInterrupt


def resolved(path: str | Path, what: str = "the output") -> Path:
    """``path`` with its symbolic links followed; a loop of links is a one-line SosmcError naming ``what``."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError):  # Python 3.11-3.12 raise RuntimeError for a loop, later ones OSError
        raise SosmcError(f"{what} '{path}' is a loop of symbolic links; remove the links or choose another "
                         "path") from None


def check_links(path: str | Path, what: str = "--out") -> None:
    """A folder ``path`` that a symbolic link blocks: a loop of links (:func:`resolved`), or a link to nothing,
    ``path`` itself or a folder above it, which no folder can be made through. A one-line SosmcError naming the
    link, its missing target and the fix (a ConfigError)."""
    resolved(path, what)
    path = Path(path)
    for p in (path, *path.parents):
        if p.is_symlink() and not p.exists():
            where = f"'{path}' is a symbolic link" if p == path else f"'{path}': '{p}' is a symbolic link"
            raise ConfigError(f"{what} {where} to '{os.readlink(p)}', which does not exist; remove the link, create "
                              f"its target folder, or choose another {what}")


def output_file_ok(path: str | Path, what: str = "the output") -> None:
    """Before any work: ``path`` is not a folder, and its folder exists and can be written in (else a one-line
    SosmcError naming ``what``, the path and the fix). A symbolic link is checked where it points, where
    :func:`atomic_write` writes."""
    path = Path(path)
    if path.is_dir():
        raise SosmcError(f"{what} '{path}' is a folder; give a file name inside it")
    parent = resolved(path, what).parent
    shown = str(parent) if path.is_symlink() else str(path.parent)  # the folder a link leads to, not the link's
    if parent.exists() and not parent.is_dir():
        raise SosmcError(f"{what} '{path}': '{shown}' is a file, not a folder; choose another path")
    if not parent.is_dir():
        raise SosmcError(f"{what} '{path}': the folder '{shown}' does not exist; create it first")
    if write_problem(parent):
        raise SosmcError(f"{what} '{path}': cannot write in the folder '{shown}'; choose another folder or fix "
                         "its permissions")


def write_problem(folder: str | Path) -> str | None:
    """Why no file can be created in ``folder`` (the system's reason), or None if one can: tried, not guessed
    from permission bits (root, ACLs, read-only file systems, /proc)."""
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".sosmc-probe-"):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)


def make_output_folder(out: Path, inside: tuple[str, ...] = ()) -> list[Path]:
    """Make the output folder ``out`` (and its subfolders ``inside``) where missing and try a file in each, before
    any work; return the folders made here, outermost first (for :func:`remove_made`). A one-line ConfigError
    names a file in the way, a blocking link or a folder that cannot be written in."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out '{out}' exists and is not a folder; choose another --out")
    check_links(out)
    made: list[Path] = []
    for folder in (out, *(out / name for name in inside)):
        try:
            for p in reversed([folder, *folder.parents]):
                if not p.exists():
                    p.mkdir()
                    made.append(p)
        except OSError as exc:
            remove_made(made)
            raise ConfigError(f"--out '{out}' is not writable ({exc.strerror or exc}); choose another --out or "
                              "fix its permissions (nothing was computed)") from None
        why = write_problem(folder)
        if why:
            remove_made(made)
            raise ConfigError(f"--out '{out}' is not writable ({why}); choose another --out or fix its "
                              "permissions (nothing was computed)")
    return made


def remove_made(made: list[Path]) -> None:
    """Remove the folders :func:`make_output_folder` made, innermost first, each only if it is still empty."""
    for p in reversed(made):
        with contextlib.suppress(OSError):
            p.rmdir()
