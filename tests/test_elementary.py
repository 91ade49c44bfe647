"""The polynomial sin, cos, tan, tanh of the compiled loop: accurate to the last bits, differentiable, and the
reason a batched loop has no library calls left in it."""

import jax
import numpy as np
import pytest

import sosmc  # noqa: F401  (float64)
from sosmc.model import elementary as E

RNG = np.random.default_rng(12)


def ulps(got, want):
    got, want = np.asarray(got), np.asarray(want)
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))


def sample(bound, n=100_000):
    x = RNG.uniform(-bound, bound, n)
    return np.concatenate([x, RNG.uniform(-1e-9, 1e-9, 1000), [0.0, -0.0]])


@pytest.mark.parametrize("bound", [np.pi / 4, 4.0, 1e3, 1e5, E.EXACT_REDUCTION])
@pytest.mark.parametrize("name", ["sin", "cos"])
def test_sin_cos_within_one_ulp_of_numpy(name, bound):
    x = sample(bound)
    assert ulps(jax.jit(getattr(E, name))(x), getattr(np, name)(x)).max() <= 1.0


def test_sin_cos_near_the_quadrant_boundaries():
    """Next to k pi/2 the reduction cancels most bits: the double-double remainder keeps them."""
    k = np.arange(1, 100_000, dtype=float)
    x = np.concatenate([np.nextafter(k * np.pi / 2, 0), np.nextafter(k * np.pi / 2, np.inf)])
    assert ulps(jax.jit(E.sin)(x), np.sin(x)).max() <= 1.0
    assert ulps(jax.jit(E.cos)(x), np.cos(x)).max() <= 1.0


@pytest.mark.parametrize("bound", [0.1, 0.625, 3.0, 25.0, 1e3])
def test_tanh_within_two_ulp_of_numpy(bound):
    x = sample(bound)
    assert ulps(jax.jit(E.tanh)(x), np.tanh(x)).max() <= 2.0


def test_tanh_takes_its_near_zero_branch_only_where_it_serves_every_argument_and_the_bits_are_the_same():
    """tanh branches on |x| < 0.625 for all its arguments at once: the near-zero rational alone, else the form that
    serves every x. Both give the bits of the latter, scalar or array, one argument or several, batched or not;
    under vmap the batch branches as one (a cond on a per-run predicate would compute both branches)."""
    near, far = RNG.uniform(-0.6249, 0.6249, 200), np.concatenate([RNG.uniform(-30, 30, 200), [0.625, -0.625]])
    for x in (near, far, np.concatenate([near, far])):
        want = np.asarray(jax.jit(E.rare_tanh_anywhere)(x))
        np.testing.assert_array_equal(jax.jit(E.tanh)(x), want)
        np.testing.assert_array_equal(jax.jit(jax.vmap(E.tanh))(x), want)
        np.testing.assert_array_equal([float(jax.jit(E.tanh)(v)) for v in x[:20]], want[:20])
    a, b = jax.jit(E.tanh_each)(near[:5], far[:3])
    np.testing.assert_array_equal(a, jax.jit(E.rare_tanh_anywhere)(near[:5]))
    np.testing.assert_array_equal(b, jax.jit(E.rare_tanh_anywhere)(far[:3]))
    assert "cond[" in str(jax.make_jaxpr(E.tanh)(0.1)) and "cond[" in str(jax.make_jaxpr(E.tanh_each)(0.1, 0.2))
    for fn in (E.tanh, jax.grad(E.tanh)):  # batched: a cond on the whole batch (a per-run one would be a select)
        assert "cond[" in str(jax.make_jaxpr(jax.vmap(fn))(near))
    with pytest.MonkeyPatch.context() as mp:  # on an accelerator: no branch, batched or not
        mp.setattr(jax, "default_backend", lambda: "gpu")
        x = near[:33].reshape(11, 3)  # a shape traced nowhere else: JAX reuses a trace of the same shape
        assert "cond[" not in str(jax.make_jaxpr(E.tanh)(x)) + str(jax.make_jaxpr(E.erfinv)(x))
        assert "cond[" not in str(jax.make_jaxpr(jax.vmap(E.tanh))(x))
        np.testing.assert_array_equal(jax.jit(E.tanh)(x), jax.jit(E.rare_tanh_anywhere)(x))
    g = jax.grad(lambda u, v: sum(E.tanh_each(u, v)), argnums=(0, 1))(0.3, 2.0)
    np.testing.assert_allclose(g, [1 - np.tanh(0.3) ** 2, 1 - np.tanh(2.0) ** 2], rtol=0, atol=1e-15)
    # as tanh, in float64 whatever the arguments' type, and no arguments give no values
    for t in E.tanh_each(np.float32(0.3), 2, [0.1, 3.0]):
        assert t.dtype == np.float64
    np.testing.assert_array_equal(E.tanh_each(np.float32(0.3))[0], jax.jit(E.tanh)(np.float64(np.float32(0.3))))
    assert E.tanh_each() == ()


def test_tan_within_three_ulp_of_numpy():
    x = sample(1.5)
    assert ulps(jax.jit(E.tan)(x), np.tan(x)).max() <= 3.0


def test_special_values():
    assert float(E.tanh(np.inf)) == 1.0 and float(E.tanh(-np.inf)) == -1.0
    assert np.isnan(float(E.tanh(np.nan))) and np.isnan(float(E.sin(np.nan))) and np.isnan(float(E.cos(np.inf)))
    assert float(E.sin(0.0)) == 0.0 and float(E.cos(0.0)) == 1.0 and float(E.tanh(0.0)) == 0.0


def test_derivatives_are_the_analytic_ones_at_every_order():
    x = np.linspace(-7.0, 7.0, 41)
    d = jax.vmap(jax.grad(E.sin))(x)
    np.testing.assert_array_equal(d, jax.vmap(E.cos)(x))
    np.testing.assert_allclose(jax.vmap(jax.grad(jax.grad(E.sin)))(x), -np.sin(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.grad(jax.grad(jax.grad(E.cos))))(x), np.sin(x), rtol=0, atol=1e-15)
    t = np.tanh(x)
    # 1 - tanh^2 cancels where tanh ~ 1: a 1-ulp tanh is then a 1e-16 absolute (not relative) difference
    np.testing.assert_allclose(jax.vmap(jax.grad(E.tanh))(x), 1 - t**2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.grad(jax.grad(E.tanh)))(x), -2 * t * (1 - t**2), rtol=0, atol=1e-15)


def test_wrapped_abs_is_the_angle_between_headings():
    a = RNG.uniform(-50.0, 50.0, 10_000)
    want = np.abs(np.arctan2(np.sin(a), np.cos(a)))
    np.testing.assert_allclose(E.wrapped_abs(a), want, rtol=0, atol=2e-14)
    assert float(E.wrapped_abs(np.pi)) == pytest.approx(np.pi) and float(E.wrapped_abs(-2 * np.pi)) == 0.0


def test_a_batched_closed_loop_calls_no_library_function():
    """The compiled batched SMC loop (model, controller, payload excitation, reference, metrics) holds no
    sine, cosine, tanh or atan2 operation: each would be a scalar library call per run and step."""
    from sosmc.io.scenarios import load_scenario
    from sosmc.model.plant import draw_random
    from sosmc.io.uncertainty import random_bounds
    from sosmc.sim.batch import _kernel
    from sosmc.sim.loop import numerics_of

    scn = load_scenario("lawnmower_25x15")
    uncs = jax.vmap(lambda i: draw_random(jax.random.fold_in(jax.random.PRNGKey(0), i), random_bounds()))(
        np.arange(8))
    fn = _kernel(frozenset({"unc"}), scn.dt, 10, False, 1, 1, True, numerics_of("exact"))
    hlo = fn.lower(scn.vehicle, uncs, scn.reference, scn.controller("smc"), scn.initial_state(), None, None,
                   None).as_text()
    for op in ("sine", "cosine", "tanh", "atan2", "tan"):
        assert f"stablehlo.{op} " not in hlo and f"= {op}(" not in hlo, op


def test_erfinv_within_five_ulp_of_scipy_into_the_far_tails():
    """Central, tails and the last doubles below 1 (|x| = 1 - k 2^-53), where 1 - x^2 keeps its digits only as
    (1 - |x|)(1 + |x|); SciPy's own erfinv is within 2 ulp of the true value there."""
    from scipy.special import erfinv

    k = np.arange(1, 200, dtype=float)
    x = np.concatenate([RNG.uniform(-1, 1, 100_000), 1 - 10 ** RNG.uniform(-16, -0.5, 50_000), 10 ** RNG.uniform(-300, 0, 2000),
                        1 - k * 2.0**-53, -(1 - k * 2.0**-53), [0.998, 0.9981, -0.99999988]])
    got, want = np.asarray(jax.jit(E.erfinv)(x)), erfinv(x)
    assert ulps(got, want).max() <= 5.0
    special = np.asarray(E.erfinv(np.array([1.0, -1.0, 1.5, -2.0, np.nan, 0.0])))
    np.testing.assert_array_equal(special[:2], [np.inf, -np.inf])
    assert np.isnan(special[2:5]).all() and special[5] == 0.0


def test_normal_draws_are_jax_randoms_to_rounding():
    """The same bits and the same uniform as jax.random.normal, through erfinv: equal to rounding, except where
    XLA's erf_inv is inexact (beyond about 3 standard deviations, up to 1e-10 of the draw, 5 and more)."""
    key = jax.random.PRNGKey(11)
    got, want = np.asarray(E.normal(key, (2_000_000,))), np.asarray(jax.random.normal(key, (2_000_000,)))
    rel = np.abs(got - want) / np.abs(want)
    assert rel.max() <= 2e-10 and np.abs(want).max() > 4.5
    assert rel[np.abs(want) < 3.0].max() <= 1e-14
    assert abs(got.mean()) < 0.01 and abs(got.std() - 1.0) < 0.01


def test_erfinvs_log_within_one_ulp_of_numpy():
    """The logarithm erfinv takes, from the bits of its argument (no library call), over every binade."""
    x = np.concatenate([10 ** RNG.uniform(-307, 308, 100_000), RNG.uniform(0.5, 2.0, 100_000), [1.0, 2.0, 0.5, 2.0**-1022]])
    assert ulps(jax.jit(E._log)(x), np.log(x)).max() <= 1.0


def test_erfinvs_derivative_is_the_analytic_one():
    x = np.array([-0.999, -0.5, 0.0, 0.3, 0.99])
    got = np.asarray(jax.vmap(jax.grad(E.erfinv))(x))
    np.testing.assert_allclose(got, np.sqrt(np.pi) / 2 * np.exp(np.asarray(E.erfinv(x)) ** 2), rtol=1e-14)
