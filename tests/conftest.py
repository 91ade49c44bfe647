import os
import shutil
import tempfile

import pytest

# The suite runs the JAX loop, the reference: batched runs compile no C (each configuration's kernel
# would cost a compiler run). tests/test_native.py asks for the compiled loop and compares the two.
os.environ.setdefault("SOSMC_NATIVE", "0")
os.environ.setdefault("SOSMC_JAX_CACHE", "0")  # no compiled programs kept in ~/.cache by a test

import sosmc  # noqa: E402
from sosmc._jax import MIN_CACHED_COMPILE_S, jax  # noqa: E402

# The test processes (this one and pytest-xdist's workers, which inherit the variable) share one compilation
# cache for the session, so that a program one worker compiled is read back by the others; pytest_unconfigure
# removes it. The `sosmc` subprocesses of some tests keep SOSMC_JAX_CACHE=0: they compile as a user's first run.
_OWN_CACHE = None
if "SOSMC_TESTS_JAX_CACHE" not in os.environ:
    _OWN_CACHE = os.environ["SOSMC_TESTS_JAX_CACHE"] = tempfile.mkdtemp(prefix="sosmc-tests-jax-")
jax.config.update("jax_compilation_cache_dir", os.environ["SOSMC_TESTS_JAX_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_S)


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:  # only the process that made it: the workers inherit the variable
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject.toml): one worker per core this process may use (not the host's count), at most 8:
    each worker imports JAX and compiles the programs of its tests itself, so each adds that memory and work."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 8))


@pytest.fixture(scope="session")
def auv150():
    return sosmc.load_vehicle("auv150")


@pytest.fixture(scope="session")
def free6(auv150):
    """The AUV-150 with every DOF free and six inputs (no locked roll), for full 6-DOF checks."""
    import jax.numpy as jnp

    return auv150.replace(B=jnp.eye(6), inputs=("X", "Y", "Z", "K", "M", "N"), free=(0, 1, 2, 3, 4, 5))


@pytest.fixture(scope="session")
def paper_runs():
    """Full-length depth and heading runs on the paper's plant, shared by the end-state tests."""
    out = {}
    for name in ("depth", "heading"):
        for c in ("smc", "sosmc"):
            out[name, c] = sosmc.simulate(name, c, record=False)
    return out
