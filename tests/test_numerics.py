"""The authors' numerics (numerics = "authors"): an emulated Simulink Derivative block, ode5, and what they do.

The Derivative block outputs 0 at its first evaluation and the exact slope of a ramp once a
major step is stored; ode5 is 5th order; with the blocks replaced by exact derivatives the
every-stage ode5 loop flies the same trajectory as the exact RK4 loop, so what the authors'
numerics change is the feed-forward, not the flight.
"""

import jax
import numpy as np
import pytest

import sosmc
from sosmc._jax import jnp
from sosmc.errors import ConfigError
from sosmc.sim.batch import simulate_batch
from sosmc.sim.feedforward import Derivatives, Numerics, slope, store
from sosmc.model.integrators import ODE5_C, ode5
from sosmc.sim.loop import closed_loop
from sosmc.model.reference import RefPoint


def test_derivative_block_is_zero_first_then_the_exact_slope_of_a_ramp():
    a, b, h = 0.7, -2.0, 0.1
    u = lambda t: jnp.asarray([a * t + b, 3.0 * a * t])  # noqa: E731
    db = Derivatives.empty(2)
    assert np.all(np.asarray(slope(db.t, db.eta, db.count, jnp.asarray(0.0), u(0.0))) == 0.0)
    for k in range(4):
        t = k * h
        major = slope(db.t, db.eta, db.count, jnp.asarray(t), u(t))  # the major step's output, before storing
        if k == 0:
            assert np.all(np.asarray(major) == 0.0)
        else:
            np.testing.assert_allclose(np.asarray(major), [a, 3 * a], rtol=1e-12)
        db = store(db, jnp.asarray(t), RefPoint(u(t), u(t), u(t), u(t)))
        for c in ODE5_C[1:]:  # minor steps inside the step see the newest stored sample
            np.testing.assert_allclose(np.asarray(slope(db.t, db.eta, db.count, jnp.asarray(t + c * h), u(t + c * h))),
                                       [a, 3 * a], rtol=1e-9)
        # at the stored time itself the block looks one sample further back (strictly earlier times only)
        expected = [0.0, 0.0] if k == 0 else [a, 3 * a]
        np.testing.assert_allclose(np.asarray(slope(db.t, db.eta, db.count, jnp.asarray(t), u(t))), expected,
                                   rtol=1e-12, atol=1e-15)


def test_ode5_converges_at_fifth_order():
    """Error ratio ~32 when h halves (pendulum over 2 s against a fine-step solution)."""
    f = lambda y, _: jnp.stack([y[1], -jnp.sin(y[0])])  # noqa: E731

    def run(h, T=2.0):
        step = lambda _, y: ode5(f, y, h, ODE5_C)  # noqa: E731
        return np.asarray(jax.jit(lambda y: jax.lax.fori_loop(0, int(round(T / h)), step, y))(jnp.array([1.0, 0.0])))

    fine = run(0.005)
    e = [np.linalg.norm(run(h) - fine) for h in (0.2, 0.1, 0.05)]
    for coarse, finer in zip(e, e[1:]):
        assert 28 < coarse / finer < 36


@pytest.mark.parametrize("controller", ["smc", "sosmc"])
def test_with_exact_derivatives_the_authors_loop_flies_the_exact_loops_trajectory(controller):
    """ode5 at 0.1 s with the controller at every stage and exact feed-forward = RK4 at 0.01 s, held control."""
    scn = sosmc.load_scenario("heading")
    ctrl = scn.controller(controller)
    args = (scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl, scn.initial_state())
    exact = closed_loop(*args, dt=0.01, n_steps=3000, record=True, record_every=10)
    stages = closed_loop(*args, dt=0.1, n_steps=300, record=True, numerics=Numerics("ode5", False, "exact"))
    x_exact, x_stage = np.asarray(exact.records["x"]), np.asarray(stages.records["x"])
    assert x_exact.shape == x_stage.shape == (301, 10)
    np.testing.assert_allclose(x_stage, x_exact, atol=2e-3)  # m, m/s, rad: the same flight (start within 1 %)
    np.testing.assert_allclose(x_stage[-1], x_exact[-1], atol=1e-6)
    f_exact, f_stage = np.asarray(exact.records["f"]), np.asarray(stages.records["f"])
    np.testing.assert_allclose(f_stage[10:], f_exact[10:], rtol=0, atol=0.02 * np.abs(f_exact[10:]).max())
    # ...while the Derivative blocks change the start: a force spike at the first minor-step sample
    authors = closed_loop(*args, dt=0.1, n_steps=300, record=True, numerics="authors")
    f_auth = np.abs(np.asarray(authors.records["f"]))
    assert f_auth[1].max() > 10 * np.median(f_auth.max(axis=1))
    assert f_auth[1, 0] > 5 * abs(f_exact[1, 0])  # surge, at t = 0.1 s


def test_authors_numerics_batches_like_the_exact_loop():
    scn = sosmc.load_scenario("heading")
    ctrl = scn.controller("sosmc")
    veh, ref = scn.vehicle, scn.reference
    uncs = sosmc.sim.batch.stack([sosmc.named_uncertainty("none"), scn.plant_uncertainty()])
    out = simulate_batch(veh, uncs, ref, ctrl, scn.initial_state(), dt=0.1, n_steps=100, numerics="authors")
    for i, unc in enumerate([sosmc.named_uncertainty("none"), scn.plant_uncertainty()]):
        one = closed_loop(veh, unc, ref, ctrl, scn.initial_state(), dt=0.1, n_steps=100, record=False,
                          numerics="authors")
        np.testing.assert_allclose(out.metrics["effort"][i], float(one.metrics["effort"]), rtol=1e-12)


def test_authors_numerics_delta_zero_is_smc_and_bad_names_are_one_line_errors():
    scn = sosmc.load_scenario("heading")
    r_smc = sosmc.simulate(scn, "smc", numerics="authors", t_final=10.0, record=False)
    sos = scn.replace(gains=scn.gains.__class__(**{**scn.gains.__dict__, "delta": (0.0,) * 6}))
    r0 = sosmc.simulate(sos, "sosmc", numerics="authors", t_final=10.0, record=False)
    assert r_smc.dt == 0.1  # the authors' step unless dt is given
    np.testing.assert_allclose(r0.metrics["effort"], r_smc.metrics["effort"], rtol=1e-10)
    with pytest.raises(ConfigError, match="unknown numerics 'simulink'"):
        sosmc.simulate(scn, "smc", numerics="simulink")


def test_reproduce_writes_both_blocks_and_the_authors_savings_are_positive(tmp_path):
    from sosmc.studies.reproduce import reproduce

    s = reproduce(tmp_path, scenarios=("heading",), figures=False, coarse_dt=0.0)
    assert set(s) >= {"scenarios", "authors_numerics"}
    for block in ("scenarios", "authors_numerics"):
        h = s[block]["heading"]
        assert set(h) >= {"smc", "sosmc", "effort_improvement_pct", "effort_improvement_after_1s_pct",
                          "first_sample_share_pct", "paper"}
    a = s["authors_numerics"]["heading"]
    assert a["effort_improvement_pct"] > 0 and a["effort_improvement_after_1s_pct"] > 0
    # the start-up sample holds far more of the authors' SMC effort than of the exact loop's
    assert a["first_sample_share_pct"] > 10 * s["scenarios"]["heading"]["first_sample_share_pct"]
    assert a["dt"] == 0.1 and s["scenarios"]["heading"]["dt"] == 0.01
