"""Kernels compiled when sosmc was installed: the shipped scenarios' Monte Carlo loops, no compiler needed.

The loop's C is generated from the model for each configuration (:mod:`.emit`). For a
``sosmc montecarlo`` chunk of each shipped scenario, both controllers, at 4 and 8 lanes
(:mod:`sosmc.studies.montecarlo.kernels`) the generated sources are kept in ``prebuilt/`` beside this module, named by their SHA-256, and
the package's build (CMake through scikit-build-core, ``CMakeLists.txt``) compiles each of them once per
instruction set: AVX-512 (8 lanes), AVX2 with FMA (4 lanes) and the architecture's baseline (4 lanes)
into one shared library, ``_kernels``. At run time a generated source whose hash is here runs the best
variant this CPU supports (:func:`find`); any other source is compiled on the spot
(:mod:`.toolchain`), and without a compiler the JAX loop runs.

``python -m sosmc.studies.montecarlo.kernels`` regenerates the sources (after a change to the model or the
generator, or for another JAX version: the jaxpr, and so the C, is JAX's); ``SOSMC_PREBUILT=0`` ignores
the library.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
from functools import lru_cache
from importlib import metadata
from pathlib import Path

from ...errors import ConfigError

HERE = Path(__file__).with_name("prebuilt")
MANIFEST = HERE / "manifest.json"
LIBRARY = "_kernels"  # lib_kernels.so / .dylib / .dll beside this module, from the build
# instruction sets, best first: (name, lanes of the sources compiled for it, the level sosmc_cpu_level() reports)
ISAS = (("avx512", 8, 2), ("avx2", 4, 1), ("base", 4, 0))


def digest(source: str) -> str:
    """The name of a generated source: the SHA-256 of its text (hex)."""
    return hashlib.sha256(source.encode()).hexdigest()


def symbol(full_digest: str, isa: str) -> str:
    """The exported name of a source's kernel compiled for ``isa`` (CMakeLists.txt makes the same)."""
    return f"sosmc_{full_digest[:16]}_{isa}"


OFF, ON = ("0", "false", "no", "off"), ("", "1", "true", "yes", "on")


def setting() -> str:
    """``SOSMC_PREBUILT``, checked: on (the default), off, or the best instruction set to use (for comparisons)."""
    value = os.environ.get("SOSMC_PREBUILT", "").strip().lower()
    if value not in OFF + ON + tuple(isa for isa, _, _ in ISAS):
        raise ConfigError(f"SOSMC_PREBUILT={value!r} is not understood; use 1 (the installed kernels), 0 (none) or "
                          f"the best instruction set to use: {', '.join(isa for isa, _, _ in ISAS)}")
    return "off" if value in OFF else "on" if value in ON else value


def enabled() -> bool:
    """Whether installed kernels are used: unless ``SOSMC_PREBUILT`` is 0."""
    return setting() != "off"


def level(lib) -> int:
    """The best instruction set to use: this CPU's, lowered by ``SOSMC_PREBUILT=<isa>``."""
    asked = setting()
    return min([int(lib.sosmc_cpu_level())] + [need for isa, _, need in ISAS if isa == asked])


NAMES = (f"lib{LIBRARY}.so", f"lib{LIBRARY}.dylib", f"{LIBRARY}.dll")


def _library_path() -> Path | None:
    """Beside this module (an installed package), else where the installed files say (an editable install)."""
    for name in NAMES:
        if Path(__file__).with_name(name).exists():
            return Path(__file__).with_name(name)
    try:
        for f in metadata.files("sosmc") or ():
            if f.name in NAMES and f.parent.name == "native":
                return Path(f.locate())
    except metadata.PackageNotFoundError:  # not installed: a source tree on sys.path
        pass
    return None


@lru_cache(maxsize=1)
def library() -> ctypes.CDLL | None:
    """The installed kernel library, or None (not built: no compiler at install time, or not installed)."""
    path = _library_path()
    if path is None or not path.exists():
        return None
    try:
        lib = ctypes.CDLL(str(path))
        lib.sosmc_cpu_level.restype = ctypes.c_int
        return lib
    except (OSError, AttributeError):
        return None


@lru_cache(maxsize=1)
def shipped() -> dict[str, int]:
    """{digest: lanes} of the sources the build compiled (the manifest); empty if it is missing or damaged (the
    loops are then compiled on first use, as if nothing were installed)."""
    try:
        kernels = json.loads(MANIFEST.read_text())["kernels"]
        return {str(k): int(v["lanes"]) for k, v in kernels.items()}
    except Exception:  # noqa: BLE001 -- any damage means: no installed kernels
        return {}


def find(source: str):
    """The installed kernel for exactly this generated ``source`` (a ctypes function, as
    :func:`.toolchain.build` returns) in the best instruction set this CPU runs, with its name; or None."""
    if not enabled():
        return None
    lib, h = library(), digest(source)
    if lib is None or h not in shipped():
        return None
    best = level(lib)
    for isa, lanes, need in ISAS:
        if need <= best and lanes == shipped()[h]:
            try:
                fn = getattr(lib, symbol(h, isa))
            except AttributeError:  # not compiled on this architecture
                continue
            fn.restype = None
            fn.argtypes = [ctypes.c_longlong, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]
            return fn, isa
    return None
