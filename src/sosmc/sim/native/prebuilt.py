"""Kernels compiled when sosmc was installed: the shipped scenarios' Monte Carlo loops, no compiler needed.

The loop's C is generated from the model for each configuration (:mod:`.emit`). For a
``sosmc montecarlo`` chunk of each of :data:`SHIPPED_SCENARIOS`, both controllers, at 4 and 8 lanes (the
heading step's runs are too short to take the compiled loop; the three lawn-mowers share theirs) the generated sources are kept in ``prebuilt/`` beside this module, named by their SHA-256, and
the package's build (CMake through scikit-build-core, ``CMakeLists.txt``) compiles each of them once per
instruction set: AVX-512 (8 lanes), AVX2 with FMA (4 lanes) and the architecture's baseline (4 lanes)
into one shared library, ``_kernels``. At run time a generated source whose hash is here runs the best
variant this CPU supports (:func:`find`); any other source is compiled on the spot
(:mod:`.toolchain`), and without a compiler the JAX loop runs.

``python -m sosmc.sim.native`` regenerates the sources (after a change to the model or the
generator, or for another JAX version: the jaxpr, and so the C, is JAX's); ``SOSMC_PREBUILT=0`` ignores
the library.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
from functools import lru_cache
from pathlib import Path

HERE = Path(__file__).with_name("prebuilt")
MANIFEST = HERE / "manifest.json"
LIBRARY = "_kernels"  # lib_kernels.so / .dylib / .dll beside this module, from the build
SHIPPED_SCENARIOS = ("depth", "heading", "lawnmower_20x10", "lawnmower_25x15", "lawnmower_30x20")
SHIPPED_LANES = (4, 8)
# instruction sets, best first: (name, lanes of the sources compiled for it, the level sosmc_cpu_level() reports)
ISAS = (("avx512", 8, 2), ("avx2", 4, 1), ("base", 4, 0))


def digest(source: str) -> str:
    """The name of a generated source: the SHA-256 of its text (hex)."""
    return hashlib.sha256(source.encode()).hexdigest()


def symbol(full_digest: str, isa: str) -> str:
    """The exported name of a source's kernel compiled for ``isa`` (CMakeLists.txt makes the same)."""
    return f"sosmc_{full_digest[:16]}_{isa}"


def enabled() -> bool:
    """Whether installed kernels are used: unless ``SOSMC_PREBUILT`` is 0 (it may also name the best instruction
    set to use, ``avx2`` or ``base``, for comparisons)."""
    return os.environ.get("SOSMC_PREBUILT", "1").strip().lower() not in ("0", "false", "no", "off")


def level(lib) -> int:
    """The best instruction set to use: this CPU's, lowered by ``SOSMC_PREBUILT=<isa>``."""
    have = int(lib.sosmc_cpu_level())
    asked = os.environ.get("SOSMC_PREBUILT", "").strip().lower()
    return min([have] + [need for isa, _, need in ISAS if isa == asked])


NAMES = (f"lib{LIBRARY}.so", f"lib{LIBRARY}.dylib", f"{LIBRARY}.dll")


def _library_path() -> Path | None:
    """Beside this module (an installed package), else where the installed files say (an editable install)."""
    for name in NAMES:
        if Path(__file__).with_name(name).exists():
            return Path(__file__).with_name(name)
    try:
        from importlib import metadata

        for f in metadata.files("sosmc") or ():
            if f.name in NAMES and f.parent.name == "native":
                return Path(f.locate())
    except (ImportError, metadata.PackageNotFoundError):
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
    """{digest: lanes} of the sources the build compiled (the manifest); empty if there is none."""
    try:
        return {k: int(v["lanes"]) for k, v in json.loads(MANIFEST.read_text())["kernels"].items()}
    except (OSError, ValueError, KeyError, TypeError):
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


# --------------------------------------------------------------------------- regenerating the sources
def generate() -> dict[str, tuple[str, dict]]:
    """{digest: (source, its lanes and the scenarios it serves)}: the loops of a Monte Carlo chunk of each of
    :data:`SHIPPED_SCENARIOS` with both controllers, traced now at each of :data:`SHIPPED_LANES` (nothing compiled)."""
    from ...studies.montecarlo.draws import _setup
    from ...studies.montecarlo.spec import make_spec
    from . import collecting

    found: dict[str, tuple[str, dict]] = {}
    for name in SHIPPED_SCENARIOS:
        spec = make_spec(name, 250)
        with collecting(SHIPPED_LANES) as programs:
            _setup(json.dumps(spec.to_dict(), sort_keys=True))
        for p in programs:
            entry = found.setdefault(digest(p.source), (p.source, dict(lanes=p.lanes, scenarios=[])))
            if name not in entry[1]["scenarios"]:
                entry[1]["scenarios"].append(name)
    return found


def write(folder: Path = HERE) -> list[Path]:
    """Regenerate ``folder``: one ``<digest>.c`` per kernel and ``manifest.json``; stale sources removed."""
    import jax

    found = generate()
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.c"):
        if old.stem not in found:
            old.unlink()
    paths = []
    for h, (source, _) in sorted(found.items()):
        path = folder / f"{h}.c"
        if not path.exists() or path.read_text() != source:
            path.write_text(source)
        paths.append(path)
    manifest = {"jax": jax.__version__, "kernels": {h: meta for h, (_, meta) in sorted(found.items())}}
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return paths
