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
    assert f"--xla_backend_extra_options={_jax._FLATTEN}=true,{_jax._SMALL_LOOP}=1000000000000,a=1" in flags
    assert _jax._VECTOR_WIDTH not in flags  # no AVX-512: XLA's own width


def test_a_users_own_threshold_and_the_opt_out_are_respected(monkeypatch):
    own = f"--xla_backend_extra_options={_jax._SMALL_LOOP}=5,{_jax._FLATTEN}=false --{_jax._VECTOR_WIDTH}=256"
    monkeypatch.setenv("XLA_FLAGS", own)
    _jax._add_xla_defaults(avx512=True)
    assert _jax.os.environ["XLA_FLAGS"] == own
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("SOSMC_XLA_DEFAULTS", "0")
    _jax._add_xla_defaults(avx512=True)
    assert _jax.os.environ["XLA_FLAGS"] == ""


def test_wide_vectors_on_an_avx512_cpu(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "")
    _jax._add_xla_defaults(avx512=True)
    assert _jax.os.environ["XLA_FLAGS"].split()[-1] == f"--{_jax._VECTOR_WIDTH}=512"
