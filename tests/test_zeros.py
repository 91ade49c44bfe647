"""The JAX loop specialised on the exact zeros of its shared inputs (sosmc.sim.zeros): the same values, without the
arithmetic the zeros annihilate, a program of its own for other zeros, and divergence found as before."""

import jax
import numpy as np
import pytest
from jax import lax

import sosmc  # noqa: F401  (float64)
from sosmc.io.scenarios import load_scenario
from sosmc.model.ops import matvec
from sosmc.sim import zeros
from sosmc.sim.batch import simulate_batch, stack
from sosmc.sim.loop import closed_loop

N_STEPS = 150


def muls(fn, *args) -> int:
    jaxpr = str(jax.make_jaxpr(fn)(*args))
    return jaxpr.count(" mul ")


def folded(fn, *args):
    return zeros.folded(fn, zeros.zero_masks(jax.tree_util.tree_leaves(args)))


def test_a_product_with_a_known_zero_is_not_computed_and_the_values_are_the_same():
    A = np.diag(np.arange(1.0, 11.0))
    A[2, 7] = -0.5  # one entry off the diagonal
    v = np.linspace(-1.05, 2.05, 10)  # no zero of its own
    g = folded(matvec, A, v)
    assert muls(matvec, A, v) == 100 and muls(g, A, v) == 11
    # the same sums less their zero terms (XLA may contract a product and a sum differently: to rounding)
    np.testing.assert_allclose(jax.jit(g)(A, v), jax.jit(matvec)(A, v), rtol=1e-15, atol=0)


def test_known_zeros_reach_into_loops_and_branches():
    """The zeros of a loop's constants are known in its body, and a branch's operands' in each branch."""
    def f(A, x):
        def step(y, _):
            y = y + 0.01 * matvec(A, y)
            return lax.cond(y[0] > 0.0, lambda z: matvec(A, z), lambda z: -z, y), None
        return lax.scan(step, x, None, length=20)[0]

    A, x = -np.eye(6), np.linspace(0.1, 0.6, 6)
    g = folded(f, A, x)
    assert muls(g, A, x) < muls(f, A, x) / 3
    np.testing.assert_allclose(jax.jit(g)(A, x), jax.jit(f)(A, x), rtol=1e-15, atol=0)


def test_known_zeros_reach_into_a_branch_whose_batched_form_is_its_own():
    """ops.cond (a custom_vmap, like the tanh's branch): a single run folds its operands' zeros in the branches;
    batched, its rule runs as before; the values are the same either way."""
    from sosmc.model.ops import cond

    def f(A, x):
        return cond(x[0] > 0.0, lambda A, z: matvec(A, z), lambda A, z: -z, A, x)

    A, x = -np.eye(6), np.linspace(0.1, 0.6, 6)
    g = folded(f, A, x)
    assert muls(g, A, x) == 6 < muls(f, A, x) == 36
    np.testing.assert_array_equal(jax.jit(g)(A, x), jax.jit(f)(A, x))
    xs = np.stack([x, -x, 2 * x])
    batched = jax.jit(jax.vmap(g, in_axes=(None, 0)))(A, xs)
    np.testing.assert_array_equal(batched, jax.jit(jax.vmap(f, in_axes=(None, 0)))(A, xs))
    np.testing.assert_array_equal(batched, np.stack([jax.jit(g)(A, r) for r in xs]))


@pytest.fixture(scope="module")
def scn():
    return load_scenario("lawnmower_25x15")


@pytest.mark.parametrize("kind", ["smc", "sosmc"])
def test_a_run_equals_the_plain_program_and_computes_fewer_products(scn, kind):
    veh, unc, ref, ctrl, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller(kind), \
        scn.initial_state()
    kw = dict(dt=scn.dt, n_steps=N_STEPS, record_every=10)
    ours, plain = closed_loop(veh, unc, ref, ctrl, x0, **kw), closed_loop.plain(veh, unc, ref, ctrl, x0, **kw)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(plain)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * max(1.0, float(np.max(np.abs(b), initial=0))))
    count = lambda fn: fn.lower(veh, unc, ref, ctrl, x0, **kw).as_text().count("stablehlo.multiply")  # noqa: E731
    assert count(closed_loop) < 0.8 * count(closed_loop.plain)


def test_other_zeros_get_their_own_program(scn):
    """A Q with an entry off its diagonal is computed with it, not with the diagonal Q's program."""
    veh, unc, ref, x0 = scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.initial_state()
    ctrl = scn.controller("sosmc")
    Q = np.array(ctrl.Q)
    Q[0, 6] = Q[6, 0] = 1.5
    other = ctrl.replace(Q=jax.numpy.asarray(Q))
    kw = dict(dt=scn.dt, n_steps=N_STEPS, record=False)
    diag, off = closed_loop(veh, unc, ref, ctrl, x0, **kw), closed_loop(veh, unc, ref, other, x0, **kw)
    want = closed_loop.plain(veh, unc, ref, other, x0, **kw)
    assert float(off.metrics["effort"]) != float(diag.metrics["effort"])
    np.testing.assert_allclose(off.metrics["effort"], want.metrics["effort"], rtol=1e-13)


def test_a_diverging_run_fails_at_the_same_step(scn):
    """A known zero times a NaN is zero, yet a blown-up run is found at the step the plain program finds it."""
    base = scn.controller("sosmc", "none")
    ctrl = base.replace(delta=np.full_like(np.asarray(base.delta), 500.0))  # f = (1 - 500) f_SMC
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl, scn.initial_state())
    kw = dict(dt=scn.dt, n_steps=N_STEPS, record=False)
    ours, plain = closed_loop(*args, **kw), closed_loop.plain(*args, **kw)
    assert bool(ours.failed) and bool(plain.failed)
    assert int(ours.fail_step) == int(plain.fail_step) > 0
    np.testing.assert_allclose(ours.x_final, plain.x_final, rtol=1e-12, atol=1e-9)
    ctrls = stack([base, ctrl])  # with_gains refuses a delta >= 1, as a scenario file does
    res = simulate_batch(*args[:3], ctrls, args[4], dt=scn.dt, n_steps=N_STEPS, batched=("ctrl",), kernel="jax")
    assert res.failed.tolist() == [False, True] and int(res.fail_step[1]) == int(plain.fail_step)


def test_inside_another_trace_the_plain_program_runs(scn):
    """Under jit, vmap or grad the arguments' values are unknown: the loop is the plain one, its values the same."""
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("smc"), scn.initial_state())
    kw = dict(dt=scn.dt, n_steps=20, record=False)
    before = len(closed_loop._programs)
    inner = jax.jit(lambda *a: closed_loop(*a, **kw).metrics["effort"])(*args)
    assert len(closed_loop._programs) == before  # nothing specialised on tracers
    np.testing.assert_array_equal(inner, closed_loop.plain(*args, **kw).metrics["effort"])


def test_zeros_are_read_only_from_small_float_arrays_that_are_shared():
    """A large array (a tabulated reference), integers, an array without zeros and one not read give no mask."""
    leaves = [np.array([0.0, 1.0]), np.ones(3), np.zeros(zeros.SMALL + 1), np.zeros(3, int), np.zeros(2)]
    masks = zeros.zero_masks(leaves, [True, True, True, True, False])
    assert masks[1:] == (None,) * 4
    assert zeros._unpack(masks[0]).tolist() == [True, False]


def test_a_failure_of_the_evaluation_costs_speed_not_the_run(monkeypatch, caplog):
    def broken(eqn, ins):
        raise KeyError("a primitive's parameter")

    monkeypatch.setattr(zeros, "_rule", broken)
    A, v = np.diag([1.0, 2.0, 3.0]), np.array([0.5, -1.5, 2.5])
    with caplog.at_level("WARNING", logger="sosmc"):
        got = jax.jit(folded(matvec, A, v))(A, v)
    np.testing.assert_array_equal(got, jax.jit(matvec)(A, v))
    assert "without its known zeros left out (KeyError" in caplog.text


def test_a_fortran_order_reshape_moves_the_zeros_with_the_values():
    A, b = np.array([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0]]), 1.0
    f = lambda A, b: jax.numpy.stack([v + b for v in jax.numpy.ravel(A, order="F")])  # noqa: E731  (each a slice)
    np.testing.assert_array_equal(jax.jit(folded(f, A, b))(A, b), jax.jit(f)(A, b))


def test_a_heading_from_atan2_does_not_flip_with_the_sign_of_a_zero():
    """A lawn-mower of zero width has vy = -0.0 or +0.0 from products with the known zero W; atan2(vy, vx < 0) is
    -pi or +pi on that sign, and gets the plain program's operands, so the heading is the plain one."""
    from sosmc.model.reference import eta_d

    ref = load_scenario("lawnmower_25x15").reference
    ref = ref.replace(params=jax.numpy.asarray([0.0, 0.0, 50.0]), yaw="tangent")
    f = jax.vmap(lambda ref, t: eta_d(ref, t)[5], in_axes=(None, 0))
    t = np.linspace(0.0, 200.0, 401)
    psi = jax.jit(folded(f, ref, t))(ref, t)
    np.testing.assert_array_equal(psi, jax.jit(f)(ref, t))
    assert np.any(psi == -np.pi) and np.any(psi == np.pi)  # both signs occur: the check has teeth


def test_static_arguments_of_other_types_get_other_programs_and_a_failed_trace_is_not_kept():
    g = zeros.Specialised(lambda x, *, n: x[: int(n)] * 1.0 if isinstance(n, bool) else x * n,
                          static_argnames=("n",))
    x = np.array([1.0, 0.0, 2.0])
    np.testing.assert_array_equal(g(x, n=2), x * 2)
    np.testing.assert_array_equal(g(x, n=2.0), x * 2.0)
    np.testing.assert_array_equal(g(x, n=True), x[:1])
    h = zeros.Specialised(lambda x, *, k: x[k], static_argnames=("k",))
    with pytest.raises(TypeError):
        h(x, k=1.5)
    assert not h._programs and float(h(x, k=2)) == 2.0
