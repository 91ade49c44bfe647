"""Compiling a generated kernel: the system C compiler, a cache keyed by source, compiler and CPU, ctypes.

The kernel is specific to one configuration (vehicle's degrees of freedom, controller, step, run
length), so it is built when first needed, for the CPU it runs on (``-march=native``: AVX-512,
AVX2 or plain SSE2, whichever the machine has), and kept in ``$SOSMC_CACHE_DIR`` (default
``~/.cache/sosmc/native``). A machine without a compiler keeps the JAX loop, but for the loops compiled when
the package was installed (:mod:`.prebuilt`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

FLAGS = ("-O2", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=fast", "-fPIC", "-shared",
         "-std=gnu11")


class BuildError(Exception):
    """No compiler, or the compiler refused the generated source (the message says which)."""


def compiler() -> str | None:
    """The C compiler: $CC, else cc, gcc or clang on PATH; None if there is none."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or (cc if Path(cc).exists() else None)
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


@lru_cache(maxsize=1)
def cpu_signature() -> str:
    """What the compiled code depends on besides its source: the machine and its CPU features."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    flags = line
                    break
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()} {flags}"


def lanes_for_cpu() -> int:
    """Runs per SIMD vector: 8 doubles where the CPU has AVX-512, else 4 (AVX2, or plain code split by GCC); 4 also
    when ``SOSMC_PREBUILT`` asks for the installed avx2 or base kernels (sosmc.sim.native.prebuilt)."""
    from .prebuilt import ISAS, setting

    if setting() in [isa for isa, lanes, _ in ISAS if lanes == 4]:
        return 4
    return 8 if " avx512f" in cpu_signature() else 4


def cache_dir() -> Path:
    root = os.environ.get("SOSMC_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "sosmc" / "native"


_LOADED: dict[str, ctypes.CDLL] = {}


def required_compiler() -> str:
    """:func:`compiler`, or :class:`BuildError` saying how to get one."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found (set CC, or install gcc or clang)")
    return cc


def build(source: str, entry: str):
    """The function ``entry`` of ``source`` compiled into a shared library (cached); raises :class:`BuildError`."""
    cc = required_compiler()
    key = hashlib.sha256("\0".join([source, cc, " ".join(FLAGS), cpu_signature()]).encode()).hexdigest()[:24]
    out_dir = cache_dir()
    lib = out_dir / f"kernel_{key}.so"
    if not lib.exists():
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BuildError(f"cannot create the kernel cache {out_dir} ({exc}); set SOSMC_CACHE_DIR") from None
        with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
            src, obj = Path(tmp) / "kernel.c", Path(tmp) / "kernel.so"
            src.write_text(source)
            proc = subprocess.run([cc, *FLAGS, str(src), "-o", str(obj), "-lm"], capture_output=True, text=True,
                                  check=False)
            if proc.returncode != 0:
                first = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
                raise BuildError(f"{cc} failed on the generated kernel: {first}")
            os.replace(obj, lib)  # atomic: a concurrent worker sees the old state or the whole library
    if str(lib) not in _LOADED:
        _LOADED[str(lib)] = ctypes.CDLL(str(lib))
    fn = getattr(_LOADED[str(lib)], entry)
    fn.restype = None
    fn.argtypes = [ctypes.c_longlong, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]
    return fn
