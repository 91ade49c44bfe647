"""Atomic writes: a reader never sees half a file, a failed write leaves the old one intact."""

from __future__ import annotations

import os
import tempfile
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
        writer(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_problem(folder: str | Path) -> str | None:
    """Why no file can be created in ``folder`` (the system's reason), or None if one can: tried, not guessed
    from permission bits (root, ACLs, read-only file systems, /proc)."""
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".sosmc-probe-"):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)
