"""SMC (Eq. 4-19) and SOSMC (Eq. 20-26) properties."""

import jax
import jax.extend.core
import numpy as np
import pytest

import sosmc
from sosmc._jax import jnp
from sosmc.control.sosmc import costate_rhs, hamiltonian, hamiltonian_gradient
from sosmc.model.plant import nominal_derivative
from sosmc.model.reference import reference_point
from sosmc.sim.loop import closed_loop, context_at

rng = np.random.default_rng(1)


@pytest.mark.parametrize("surface", ["ned", "body"])
@pytest.mark.parametrize("name", ["depth", "heading", "lawnmower_25x15"])
def test_smc_imposes_sigma_dot_equals_minus_F_on_the_nominal_plant(name, surface):
    scn = sosmc.load_scenario(name)
    veh = scn.vehicle
    import dataclasses

    scn = scn.replace(gains=dataclasses.replace(scn.gains, surface=surface))
    ctrl = scn.controller("smc")
    n = veh.n_free
    for _ in range(3):
        t = float(rng.uniform(0, scn.t_final))
        x = jnp.concatenate([jnp.asarray(rng.normal(0, 0.2, n)),
                             reference_point(veh, scn.reference, t).eta + jnp.asarray(rng.normal(0, 0.1, n))])
        f = sosmc.smc_force(veh, ctrl, x, reference_point(veh, scn.reference, t)).f
        xdot = nominal_derivative(veh, x, f)
        sigma_of = lambda tt, xx: sosmc.sliding_surface(veh, ctrl, xx, reference_point(veh, scn.reference, tt))  # noqa: E731
        sigma, sigma_dot = jax.jvp(sigma_of, (jnp.asarray(t), x), (jnp.asarray(1.0), xdot))
        np.testing.assert_allclose(np.asarray(sigma_dot), -np.asarray(sosmc.switching(ctrl, sigma)), atol=1e-9)


def test_smc_parts_sum_and_switching_form():
    scn = sosmc.load_scenario("heading")
    ctrl = scn.controller("smc")
    x = jnp.asarray(rng.normal(0, 0.3, 10))
    rp = reference_point(scn.vehicle, scn.reference, 3.0)
    p = sosmc.smc_force(scn.vehicle, ctrl, x, rp)
    np.testing.assert_allclose(np.asarray(p.f), np.asarray(p.f1 + p.f2 + p.f3), atol=1e-12)
    s = jnp.asarray(rng.normal(size=5))
    g = float(ctrl.gamma)
    expected = np.asarray(ctrl.lam) * (1 - np.exp(-g * np.asarray(s))) / (1 + np.exp(-g * np.asarray(s)))
    np.testing.assert_allclose(np.asarray(sosmc.switching(ctrl, s)), expected, atol=1e-12)


def test_hamiltonian_gradient_and_costate_are_the_derivatives_of_H():
    scn = sosmc.load_scenario("lawnmower_25x15")
    veh = scn.vehicle
    ctrl = scn.controller("sosmc")
    x, P, xd = (jnp.asarray(rng.normal(0, 0.5, 10)) for _ in range(3))
    f = jnp.asarray(rng.normal(0, 50, 5))
    H = lambda xx, ff: hamiltonian(veh, ctrl, xx, ff, P, xd)  # noqa: E731
    np.testing.assert_allclose(np.asarray(hamiltonian_gradient(veh, ctrl, f, P)),
                               np.asarray(jax.grad(H, argnums=1)(x, f)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(costate_rhs(veh, ctrl, x, xd, P)),
                               -np.asarray(jax.grad(H, argnums=0)(x, f)), rtol=1e-10, atol=1e-12)


def test_the_costate_differentiates_the_state_taken_apart():
    """(dF/dx)' P is taken with respect to the state's components, so its program holds no pad (the transpose of
    slicing an array: a zero-padded array per component, then their sum), which made a batched SOSMC loop in XLA
    1.3-1.4x slower; it equals the adjoint taken with respect to the array to rounding."""
    scn = sosmc.load_scenario("lawnmower_25x15")
    veh = scn.vehicle
    ctrl = scn.controller("sosmc")
    x, P, xd = (jnp.asarray(rng.normal(0, 0.5, 10)) for _ in range(3))
    prims = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            prims.add(eqn.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(jax.vmap(lambda xx, pp: costate_rhs(veh, ctrl, xx, xd, pp)))(x[None], P[None]).jaxpr)
    assert "pad" not in prims and "mul" in prims
    _, vjp = jax.vjp(lambda y: nominal_derivative(veh, y, jnp.zeros(5), smooth=True), x)
    np.testing.assert_allclose(np.asarray(costate_rhs(veh, ctrl, x, xd, P)),
                               -np.asarray(ctrl.Q @ (x - xd)) - np.asarray(vjp(P)[0]), rtol=1e-14, atol=1e-13)


@pytest.mark.parametrize("costate", ["windowed", "receding", "none"])
def test_delta_zero_reproduces_smc(costate):
    scn = sosmc.load_scenario("heading")
    veh, unc, x0 = scn.vehicle, scn.plant_uncertainty(), scn.initial_state()
    kw = dict(dt=0.01, n_steps=300)
    smc = closed_loop(veh, unc, scn.reference, scn.controller("smc"), x0, **kw)
    ctrl = scn.controller("sosmc", costate)
    sos = closed_loop(veh, unc, scn.reference, ctrl.replace(delta=jnp.zeros_like(ctrl.delta)), x0, **kw)
    # to rounding: the two programs are compiled separately, and XLA may order the same sums differently
    np.testing.assert_allclose(np.asarray(sos.records["x"]), np.asarray(smc.records["x"]), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(np.asarray(sos.records["f"]), np.asarray(smc.records["f"]), rtol=1e-13, atol=1e-12)
    # and a non-zero delta does change the run
    other = closed_loop(veh, unc, scn.reference, ctrl, x0, **kw)
    assert np.abs(np.asarray(other.records["f"]) - np.asarray(smc.records["f"])).max() > 1.0
    if costate != "none":
        # the costate reaches the applied force (tiny, but not zero: README and report quantify it)
        ref = closed_loop(veh, unc, scn.reference, scn.controller("sosmc", "none"), x0, **kw)
        diff = np.abs(np.asarray(other.records["f"]) - np.asarray(ref.records["f"])).max()
        assert diff > 1e-9, diff
        assert np.abs(np.asarray(other.records["P"])).max() > 1e-3


def test_no_costate_mode_is_the_scaled_smc_force():
    scn = sosmc.load_scenario("heading")
    ctrl = scn.controller("sosmc", "none")
    x = jnp.asarray(rng.normal(0, 0.3, 10))
    rp = reference_point(scn.vehicle, scn.reference, 2.0)
    f_smc = sosmc.smc_force(scn.vehicle, ctrl, x, rp).f
    f = sosmc.sosmc_force(f_smc, hamiltonian_gradient(scn.vehicle, ctrl, f_smc, jnp.zeros(10)), ctrl.delta)
    np.testing.assert_allclose(np.asarray(f), (1 - np.asarray(ctrl.delta)) * np.asarray(f_smc), atol=1e-12)


def test_windowed_costate_resets_every_window():
    scn = sosmc.load_scenario("heading")
    out = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("sosmc", "windowed"),
                      scn.initial_state(), dt=0.01, n_steps=350)
    P = np.asarray(out.records["P"])
    norms = np.linalg.norm(P, axis=1)
    assert np.all(norms[[0, 100, 200, 300]] == 0.0)
    assert np.all(norms[[50, 150, 250]] > 0.0)


def test_a_window_longer_than_any_run_never_restarts_the_costate():
    """window = 1e300 s ended in an OverflowError (its step count, 1e302, as an integer of the program)."""
    scn = sosmc.load_scenario("heading")
    runs = [closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference,
                        scn.controller("sosmc", "windowed").replace(window=w), scn.initial_state(), dt=0.01,
                        n_steps=150) for w in (1e300, 2.0)]
    P = np.asarray(runs[0].records["P"])
    assert np.linalg.norm(P[0]) == 0.0 and np.all(np.linalg.norm(P[1:], axis=1) > 0.0)
    assert np.array_equal(P, np.asarray(runs[1].records["P"]))


def test_receding_costate_is_the_backward_heun_step_from_a_zero_terminal_costate():
    """One prediction step: P(t) = h/2 [Q e(t+h) + Q e(t) + h A(t)' Q e(t+h)] with P(t + h) = 0 (Eq. 24)."""
    from sosmc.model.integrators import rk4

    scn = sosmc.load_scenario("heading")
    veh = scn.vehicle
    h = 0.1
    ctrl = scn.controller("sosmc", "receding").replace(horizon=h, prediction_dt=h)
    x0 = scn.initial_state() + jnp.asarray(rng.normal(0, 0.05, 10))
    t = 1.0
    rp0, rp1 = reference_point(veh, scn.reference, t), reference_point(veh, scn.reference, t + h)
    f = sosmc.smc_force(veh, ctrl, x0, rp0).f
    x1 = rk4(lambda z, _: nominal_derivative(veh, z, f), x0, h, (t, t + h / 2, t + h))
    Q = np.asarray(ctrl.Q)
    e0, e1 = np.asarray(x0 - rp0.x), np.asarray(x1 - rp1.x)
    A0 = np.asarray(jax.jacfwd(lambda z: nominal_derivative(veh, z, jnp.zeros(5), smooth=True))(x0))
    expected = 0.5 * h * (Q @ e1 + Q @ e0 + h * A0.T @ (Q @ e1))
    P = sosmc.receding_costate(veh, ctrl, x0, context_at(veh, scn.reference, ctrl, t))
    np.testing.assert_allclose(np.asarray(P), expected, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(expected) > 0


def test_receding_costate_over_several_prediction_steps_matches_a_plain_loop():
    """K = 3 prediction steps: forward RK4 under SMC, then backward Heun from P(t + T_h) = 0, written out by hand."""
    scn = sosmc.load_scenario("lawnmower_25x15")
    veh = scn.vehicle
    h, K, t = 0.1, 3, 7.0
    ctrl = scn.controller("sosmc", "receding").replace(horizon=K * h, prediction_dt=h)
    x0 = scn.initial_state() + jnp.asarray(rng.normal(0, 0.05, 10))
    F = lambda z, f: np.asarray(nominal_derivative(veh, jnp.asarray(z), jnp.asarray(f)))  # noqa: E731
    A = lambda z: np.asarray(jax.jacfwd(lambda y: nominal_derivative(veh, y, jnp.zeros(5), smooth=True))(jnp.asarray(z)))  # noqa: E731
    xs, xds = [np.asarray(x0)], []
    for k in range(K + 1):
        rp = reference_point(veh, scn.reference, t + k * h)
        xds.append(np.asarray(rp.x))
        if k == K:
            break
        y = xs[-1]
        f = np.asarray(sosmc.smc_force(veh, ctrl, jnp.asarray(y), rp).f)
        k1 = F(y, f); k2 = F(y + h / 2 * k1, f); k3 = F(y + h / 2 * k2, f); k4 = F(y + h * k3, f)  # noqa: E702
        xs.append(y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    Q = np.asarray(ctrl.Q)
    g = lambda k, P: Q @ (xs[k] - xds[k]) + A(xs[k]).T @ P  # noqa: E731  (dP/d(-t))
    P = np.zeros(10)
    for k in range(K - 1, -1, -1):
        g1 = g(k + 1, P)
        P = P + h / 2 * (g1 + g(k, P + h * g1))
    np.testing.assert_allclose(np.asarray(sosmc.receding_costate(veh, ctrl, x0, context_at(veh, scn.reference, ctrl, t))), P,
                               rtol=1e-8, atol=1e-12)


def test_plan_runs_at_each_control_instant_before_output():
    """A controller's optional plan() updates its state at every control instant (k % control_every == 0),
    before output() reads it; between instants the state and the output are held."""
    import dataclasses

    from sosmc.control.protocol import Output

    @dataclasses.dataclass(frozen=True)
    class Counter:
        lookahead = None

        def init(self, veh, x0):
            return jnp.asarray(0.0)

        def plan(self, veh, ctx, x, state):
            return state + 1.0

        def output(self, veh, ctx, x, state):
            m, n = veh.B.shape[1], veh.n_free
            return Output(jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.full(n, state),
                          jnp.zeros(2 * n))

        def rate(self, veh, x, state, x_d):
            return None

        def update(self, veh, state, k, dt):
            return state

    jax.tree_util.register_dataclass(Counter, data_fields=[], meta_fields=[])
    scn = sosmc.load_scenario("depth")
    out = closed_loop(scn.vehicle, scn.plant_uncertainty("none"), scn.reference, Counter(), scn.initial_state(),
                      dt=0.01, n_steps=20, control_every=5)
    seen = np.asarray(out.records["sigma"])[:20, 0]  # the state output() saw at each step
    np.testing.assert_array_equal(seen, np.repeat([1.0, 2.0, 3.0, 4.0], 5))


def test_each_controller_says_whether_it_integrates_a_state():
    """``has_rate`` (the protocol's optional member, which spares the loop tracing ``rate``) is what ``rate`` returns:
    a derivative for the windowed costate and the PID's integral, None for every other controller."""
    from sosmc.control.tracker import Tracker
    from sosmc.sim.loop import controller_has_rate, rate_probe

    scn = sosmc.load_scenario("depth")
    veh, x0 = scn.vehicle, scn.initial_state()
    ctrls = [scn.controller("smc"), scn.controller("pid"), scn.controller("nmpc")]
    ctrls += [scn.controller("sosmc", costate) for costate in ("windowed", "receding", "none")]
    ctrls.append(Tracker(smc=scn.controller("smc"), xs=jnp.zeros((3, x0.shape[0])), fs=jnp.zeros((3, veh.B.shape[1]))))
    said = {(c.kind, getattr(c, "costate", "")): c.has_rate for c in ctrls}
    assert said == {("smc", ""): False, ("pid", ""): True, ("nmpc", ""): False, ("sosmc", "windowed"): True,
                    ("sosmc", "receding"): False, ("sosmc", "none"): False, ("tracker", ""): False}
    for c in ctrls:
        assert c.has_rate == rate_probe(veh, c, x0) == controller_has_rate(veh, c, x0), c.kind
