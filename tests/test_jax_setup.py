"""The JAX set-up: float64, and the XLA option that compiles a simulation loop as one function."""

import jax

from sosmc import _jax


def test_float64_is_on():
    assert jax.numpy.asarray(1.0).dtype == jax.numpy.float64


def test_xla_option_extends_the_users_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 --xla_backend_extra_options=a=1")
    _jax._add_xla_defaults(avx512=False)
    flags = _jax.os.environ["XLA_FLAGS"]
    assert "--xla_force_host_platform_device_count=2" in flags
    assert (f"--xla_backend_extra_options={_jax._ELEMENTAL}=true,{_jax._FLATTEN}=true,"
            f"{_jax._SMALL_LOOP}=1000000000000,a=1") in flags
    assert _jax._VECTOR_WIDTH not in flags  # no AVX-512: XLA's own width


def test_a_users_own_threshold_and_the_opt_out_are_respected(monkeypatch):
    own = f"--xla_backend_extra_options={_jax._SMALL_LOOP}=5,{_jax._FLATTEN}=false --{_jax._VECTOR_WIDTH}=256"
    monkeypatch.setenv("XLA_FLAGS", own)
    _jax._add_xla_defaults(avx512=True)  # their values kept; only the option they did not name is added
    assert _jax.os.environ["XLA_FLAGS"] == own.replace("options=", f"options={_jax._ELEMENTAL}=true,")
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("SOSMC_XLA_DEFAULTS", "0")
    _jax._add_xla_defaults(avx512=True)
    assert _jax.os.environ["XLA_FLAGS"] == ""


def test_wide_vectors_on_an_avx512_cpu(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "")
    _jax._add_xla_defaults(avx512=True)
    assert _jax.os.environ["XLA_FLAGS"].split()[-1] == f"--{_jax._VECTOR_WIDTH}=512"


def _cache_in_a_fresh_process(env_changes: dict, code: str) -> str:
    """The last line printed by ``code`` in a fresh interpreter (JAX's cache state is per process)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("SOSMC_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(env_changes)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[-1]


_PROBE = ("import jax, sosmc; from sosmc._jax import enable_compilation_cache as e; "
          "print(e(), jax.config.jax_compilation_cache_dir)")


def test_the_command_keeps_compiled_programs_where_asked_and_only_there(tmp_path):
    """The sosmc command's persistent compilation cache: a path given, turned off, an unwritable place."""
    where = tmp_path / "jax-cache"
    assert _cache_in_a_fresh_process({"SOSMC_JAX_CACHE": str(where)}, _PROBE) == f"{where} {where}"
    assert where.is_dir()
    assert _cache_in_a_fresh_process({"SOSMC_JAX_CACHE": "0"}, _PROBE) == "None None"
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    assert _cache_in_a_fresh_process({"SOSMC_JAX_CACHE": str(blocked / "cache")}, _PROBE) == "None None"
    theirs = tmp_path / "theirs"  # a cache the user set up for JAX itself is the one used
    assert _cache_in_a_fresh_process({"JAX_COMPILATION_CACHE_DIR": str(theirs)}, _PROBE) == f"{theirs} {theirs}"
    home = tmp_path / "xdg"
    assert _cache_in_a_fresh_process({"XDG_CACHE_HOME": str(home)}, _PROBE).split()[0] == str(home / "sosmc" / "jax")


def test_a_second_process_reads_the_compiled_program_back(tmp_path):
    """An entry written by one process is found by the next (JAX's cache hit counter), with the same result."""
    code = ("import jax, jax.numpy as jnp, sosmc; from sosmc._jax import enable_compilation_cache as e; e(); "
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0); "
            "hits = []; jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name)); "
            "f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T); print(float(f(jnp.ones((3, 3))).sum()), "
            "'/jax/compilation_cache/cache_hits' in hits)")
    env = {"SOSMC_JAX_CACHE": str(tmp_path)}
    first = _cache_in_a_fresh_process(env, code)
    second = _cache_in_a_fresh_process(env, code)
    assert first.split()[1] == "False" and second.split()[1] == "True"
    assert first.split()[0] == second.split()[0]


def test_an_accelerator_plugin_that_cannot_start_is_reported_in_one_line():
    """A CUDA jaxlib on a machine without a usable GPU: JAX logs the plugin's exception with its traceback, then
    computes on the CPU. Under the command (plugin_errors_in_one_line) that report is one line naming the plugin
    and the error; other records of the logger pass unchanged."""
    import io
    import logging

    logger = logging.getLogger("jax._src.xla_bridge")
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    logger.addHandler(handler)
    filters = list(logger.filters)
    try:
        _jax.plugin_errors_in_one_line()
        _jax.plugin_errors_in_one_line()  # once is enough: no second filter
        assert len(logger.filters) == len(filters) + 1
        try:  # what jax._src.xla_bridge.discover_pjrt_plugins does when a plugin's initialize() raises
            raise RuntimeError("operation cuInit(0) failed: Unknown CUDA error 303\nmore detail")
        except RuntimeError:
            logger.exception("Jax plugin configuration error: Exception when calling %s.initialize()",
                             "jax_plugins.xla_cuda12")
        logger.warning("another message %s", "kept")
    finally:
        logger.removeHandler(handler)
        logger.filters[:] = filters
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "Traceback" not in out.getvalue()
    assert lines[0].startswith("warning: JAX could not start jax_plugins.xla_cuda12 (RuntimeError: operation "
                               "cuInit(0) failed: Unknown CUDA error 303)")
    assert lines[1] == "another message kept"
