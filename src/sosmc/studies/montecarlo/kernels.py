"""The sources of the kernels compiled at install time: ``python -m sosmc.studies.montecarlo.kernels [FOLDER]``.

The package's build compiles the generated C of the shipped scenarios' Monte Carlo loops
(:mod:`sosmc.sim.native.prebuilt`). This module makes those sources: it traces a study chunk of each
scenario in :data:`SHIPPED_SCENARIOS`, both controllers, and generates each loop at each of
:data:`SHIPPED_LANES` (the heading step's runs are too short to take the compiled loop; the three
lawn-mowers share theirs). Run it after a change to the model, the controllers, the generator or the
JAX version; tests/test_prebuilt.py fails until it has run. FOLDER defaults to the package's own.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ...sim.native import collecting
from ...sim.native.prebuilt import HERE, digest
from .draws import _setup
from .spec import DEFAULT_CHUNK_SIZE, make_spec

SHIPPED_SCENARIOS = ("depth", "heading", "lawnmower_20x10", "lawnmower_25x15", "lawnmower_30x20")
SHIPPED_LANES = (4, 8)  # AVX2 and plain CPUs generate 4-lane loops, AVX-512 ones 8-lane loops


def generate() -> dict[str, tuple[str, dict]]:
    """{digest: (source, its lanes and the scenarios it serves)}, traced now; nothing is compiled."""
    found: dict[str, tuple[str, dict]] = {}
    for name in SHIPPED_SCENARIOS:
        spec = make_spec(name, DEFAULT_CHUNK_SIZE)
        with collecting(SHIPPED_LANES) as programs:
            _setup(json.dumps(spec.to_dict(), sort_keys=True))
        for p in programs:
            entry = found.setdefault(digest(p.source), (p.source, dict(lanes=p.lanes, scenarios=[])))
            if name not in entry[1]["scenarios"]:
                entry[1]["scenarios"].append(name)
    return found


def write(folder: Path = HERE) -> list[Path]:
    """Regenerate ``folder``: one ``<digest>.c`` per kernel and ``manifest.json`` (with the JAX version); sources
    no longer generated are removed."""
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


if __name__ == "__main__":
    written = write(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
    print(f"{len(written)} kernel sources in {written[0].parent if written else HERE}")
