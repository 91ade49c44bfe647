"""The kernels compiled at install time (sosmc.sim.native.prebuilt): what the model generates, run without a compiler.

The package's build compiles the generated loops of the shipped scenarios' Monte Carlo chunks once per
instruction set. These tests check that the shipped sources are exactly what the model and the generator
make now, and that a study chunk runs them, in every instruction set this CPU has, to the JAX loop's rows
within 1e-12, with no compiler anywhere.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from sosmc.sim import native
from sosmc.sim.native import prebuilt
from sosmc.studies.montecarlo import kernels
from sosmc.studies.montecarlo.cluster import timed_chunk
from sosmc.studies.montecarlo.draws import run_chunk
from sosmc.studies.montecarlo.spec import StudySpec

# the sources are the build's input, read from this checkout (an installed package keeps only the manifest)
SOURCES = Path(__file__).resolve().parents[1] / "src" / "sosmc" / "sim" / "native" / "prebuilt"
MANIFEST = json.loads((SOURCES / "manifest.json").read_text())
installed = pytest.mark.skipif(prebuilt.library() is None and native.compiler() is None,
                               reason="installed without a C compiler: no kernel library")


def test_each_shipped_source_is_named_by_its_hash_and_listed_with_its_lanes():
    files = {p.stem: p.read_text() for p in SOURCES.glob("*.c")}
    assert files and set(files) == set(MANIFEST["kernels"])
    for digest, source in files.items():
        assert prebuilt.digest(source) == digest
        (lanes,) = re.findall(r"^#define LANES (\d+)$", source, flags=re.M)
        assert int(lanes) == MANIFEST["kernels"][digest]["lanes"]
    served = {s for meta in MANIFEST["kernels"].values() for s in meta["scenarios"]}
    assert {"depth", "lawnmower_25x15"} <= served
    assert json.loads(prebuilt.MANIFEST.read_text()) == MANIFEST  # the installed manifest is this checkout's


current = pytest.mark.skipif(jax.__version__ != MANIFEST["jax"],
                             reason=f"the shipped kernels were generated with JAX {MANIFEST['jax']}, not "
                                    f"{jax.__version__}: the jaxpr, and so the C, is JAX's (regenerate them with "
                                    "`python -m sosmc.studies.montecarlo.kernels "
                                    "src/sosmc/sim/native/prebuilt`)")


@current
def test_the_shipped_sources_are_what_the_model_generates_now():
    """One definition of the physics: the shipped C is regenerated from the JAX model, never edited."""
    now = kernels.generate()
    assert set(now) == set(MANIFEST["kernels"])
    for digest, (source, meta) in now.items():
        assert (SOURCES / f"{digest}.c").read_text() == source
        assert meta == MANIFEST["kernels"][digest]


def test_the_library_is_installed_where_a_compiler_was():
    """The build compiles the library whenever it finds a C compiler (CMakeLists.txt), so a test machine that
    has one must have it; a source tree that was never installed has none (reinstall: pip install .)."""
    if native.compiler() is None:
        pytest.skip("no C compiler here: the build may have had none either")
    assert prebuilt.library() is not None, "the kernel library is missing: reinstall the package (pip install .)"
    assert prebuilt.library().sosmc_cpu_level() in (0, 1, 2)


SPEC = StudySpec(scenario="depth", runs=8, chunk_size=8).to_dict()  # the shipped depth study, 8 runs, 300 s each


@pytest.fixture(scope="module")
def jax_rows():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOSMC_NATIVE", "0")
        return run_chunk(SPEC, 0)


def runs_here(isa: str) -> bool:
    """Whether this CPU runs the ``isa`` variant of the kernels it generates (4 lanes, or 8 with AVX-512)."""
    lib = prebuilt.library()
    ((lanes, need),) = [(lanes, need) for name, lanes, need in prebuilt.ISAS if name == isa]
    return lib is not None and need <= lib.sosmc_cpu_level() and lanes == native.lanes_for_cpu()


@installed
@current
@pytest.mark.parametrize("isa", [isa for isa, _, _ in prebuilt.ISAS])
def test_a_shipped_study_runs_the_installed_kernel_without_a_compiler(isa, jax_rows, monkeypatch, tmp_path):
    """No compiler (CC names none, and the build function refuses): the chunk still runs compiled C, the
    variant for ``isa`` where this CPU has it, and gives the JAX loop's rows."""
    if not runs_here(isa):
        pytest.skip(f"this CPU does not run the {isa} variant of the kernels it generates")
    import sosmc.sim.batch as batch

    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)  # 8 runs: a study of that size would take the JAX loop
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    monkeypatch.setenv("SOSMC_PREBUILT", isa)
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setattr(native, "_CACHE", {})

    def no_compiler(source, entry):
        raise AssertionError("a shipped kernel was compiled at run time")

    monkeypatch.setattr(native, "build", no_compiler)
    got, _, _, loops = timed_chunk(SPEC, 0)
    kernels = [fn.kernel for fn in native._CACHE.values() if callable(fn)]
    assert len(kernels) == 2 and all(k.isa == isa for k in kernels)
    assert loops == (f"installed C kernel ({isa})",)  # what the study's estimate line names
    assert list(got.columns) == list(jax_rows.columns)
    for col in jax_rows.columns:
        want, have = jax_rows[col].to_numpy(dtype=float), got[col].to_numpy(dtype=float)
        np.testing.assert_array_equal(np.isnan(have), np.isnan(want))
        ok = np.isfinite(want)
        assert np.all(np.abs(have[ok] - want[ok]) <= 1e-12 * max(1.0, float(np.abs(want[ok]).max(initial=0.0)))), col


@installed
def test_other_configurations_and_prebuilt_off_compile_at_run_time(monkeypatch):
    """A source the build did not see (a shorter run) is compiled here, and so is a shipped one with SOSMC_PREBUILT=0."""
    if native.compiler() is None:
        pytest.skip("no C compiler: only the shipped kernels run compiled")
    import sosmc.sim.batch as batch

    monkeypatch.setattr(batch, "NATIVE_MIN_WORK", 1)
    monkeypatch.setenv("SOSMC_NATIVE", "1")
    for spec, env in ((dict(SPEC, t_final=1.0), "1"), (SPEC, "0")):
        monkeypatch.setenv("SOSMC_PREBUILT", env)
        monkeypatch.setattr(native, "_CACHE", {})
        run_chunk(spec, 0)
        kernels = [fn.kernel for fn in native._CACHE.values() if callable(fn)]
        assert len(kernels) == 2 and all(k.isa is None for k in kernels)


@pytest.mark.parametrize("text", ['{"kernels": null}', '{"kernels": "x"}', '{"kernels": []}', "not json", ""])
def test_a_damaged_manifest_means_no_installed_kernels(text, monkeypatch, tmp_path):
    """A damaged manifest once raised inside the kernel lookup, which sent the whole run to JAX without even
    trying the compiler; it must read as "nothing installed" (the loop is then compiled on first use)."""
    (tmp_path / "manifest.json").write_text(text)
    monkeypatch.setattr(prebuilt, "MANIFEST", tmp_path / "manifest.json")
    prebuilt.shipped.cache_clear()
    try:
        assert prebuilt.shipped() == {}
        assert prebuilt.find((SOURCES / f"{next(iter(MANIFEST['kernels']))}.c").read_text()) is None
    finally:
        prebuilt.shipped.cache_clear()


def test_an_unknown_prebuilt_setting_is_one_clear_error(monkeypatch):
    """SOSMC_PREBUILT=avx (a typo) used to mean 'on': a comparison would silently time the wrong kernels."""
    from sosmc.errors import ConfigError

    monkeypatch.setenv("SOSMC_PREBUILT", "avx")
    with pytest.raises(ConfigError, match=r"SOSMC_PREBUILT='avx' is not understood; use 1 .* 0 .*avx512, avx2, base"):
        prebuilt.find("int x;")
    for ok, want in (("1", "on"), ("", "on"), ("off", "off"), ("AVX2", "avx2"), ("base", "base")):
        monkeypatch.setenv("SOSMC_PREBUILT", ok)
        assert prebuilt.setting() == want
