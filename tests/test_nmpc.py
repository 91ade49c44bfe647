"""Nonlinear MPC (docs/control.md, "Nonlinear MPC"): Riccati on LQ, the open-loop optimum with a whole-run horizon,
the warm start, tracking on the uncertain plant, the force box, batched runs, and the [nmpc] table's errors."""

import dataclasses
import math

import jax
import numpy as np
import pytest

import sosmc  # noqa: F401  (float64)
from sosmc._jax import jnp
from sosmc.control.nmpc import NMPC, NMPCSettings, horizon_cost, make_nmpc, solve, warm_start
from sosmc.control.protocol import Context
from sosmc.io.scenarios import builtin_path, load_scenario
from sosmc.model.plant import nominal_derivative
from sosmc.model.reference import RefPoint
from sosmc.sim.loop import context_at
from sosmc.studies.nmpc import timed_run
from sosmc.studies.optimal import discrete_cost, optimal
from sosmc.studies.run import simulate

from clihelp import assert_clean_error, invoke

# --------------------------------------------------------------------------- LQ: one iteration is Riccati
A_LQ = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-2.0, 1.0, -0.3, 0.0], [1.0, -1.0, 0.0, -0.2]])
B_LQ = np.array([[0, 0], [0, 0], [1.0, 0.0], [0.0, 0.5]])
Q_LQ = np.diag([4.0, 2.0, 0.5, 0.5])
U_LQ = np.diag([1.0, 2.0])


def _linear(veh, x, f):
    return jnp.asarray(A_LQ) @ x + jnp.asarray(B_LQ) @ f


def _rk4_discrete(A, B, h):
    """x_{k+1} = Phi x_k + Gamma u_k: RK4 with u held on x' = Ax + Bu (exact for this scheme)."""
    I = np.eye(A.shape[0])
    Ah = A * h
    Phi = I + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    Gam = h * (I + Ah / 2 + Ah @ Ah / 6 + Ah @ Ah @ Ah / 24) @ B
    return Phi, Gam


def _riccati_first(Phi, Gam, Q, U, h, r, x0):
    """The first control of the finite-horizon discrete LQ tracking problem (trapezoidal state weights):
    u_0 = -K_0 x_0 + k_0 by the backward Riccati recursion."""
    N = r.shape[0] - 1
    w = np.full(N + 1, h)
    w[0] = w[-1] = h / 2
    R = h * U
    P, p = w[N] * Q, w[N] * Q @ r[N]
    for k in range(N - 1, -1, -1):
        S = R + Gam.T @ P @ Gam
        K = np.linalg.solve(S, Gam.T @ P @ Phi)
        kff = np.linalg.solve(S, Gam.T @ p)
        p = w[k] * Q @ r[k] + (Phi - Gam @ K).T @ p
        P = w[k] * Q + Phi.T @ P @ Phi - Phi.T @ P @ Gam @ K
    return -K @ x0 + kff, K


def _lq_context(r, k=7):
    """A Context whose ahead(j) is the reference r_j (RefPoint.x = [nu; eta] = r_j, whatever the model's state)."""
    r = jnp.asarray(r)
    z = jnp.zeros(2)
    return Context(k, None, None, lambda j: RefPoint(eta=r[j, 2:], eta_dot=z, nu=r[j, :2], nu_dot=z))


@pytest.mark.parametrize("tracking", [False, True])
def test_nmpc_on_lq_is_the_riccati_feedback(tracking):
    """Linear model, quadratic cost: one DDP iteration from any warm start gives the Riccati solution, so the
    first control is -K_0 x (+ k_0 with a reference) of the finite-horizon problem."""
    h, N = 0.05, 60
    ctrl = NMPC(Q=jnp.asarray(Q_LQ), U=jnp.asarray(U_LQ), lo=-jnp.full(2, jnp.inf), hi=jnp.full(2, jnp.inf),
                steps=N, dt=h, iterations=1, first_iterations=1, shift=1, model=_linear)
    t = np.arange(N + 1) * h
    r = (np.stack([np.sin(0.5 * t), 0.5 * np.cos(0.3 * t), 0.5 * np.cos(0.5 * t), -0.15 * np.sin(0.3 * t)], 1)
         if tracking else np.zeros((N + 1, 4)))
    Phi, Gam = _rk4_discrete(A_LQ, B_LQ, h)
    rng = np.random.default_rng(3)
    plan = jax.jit(lambda x, F: ctrl.plan(None, _lq_context(r), x, F))
    for _ in range(3):
        x0 = rng.standard_normal(4)
        F_prev = 5.0 * rng.standard_normal((N, 2))  # any warm start
        u_ric, K0 = _riccati_first(Phi, Gam, Q_LQ, U_LQ, h, r, x0)
        F = np.asarray(plan(jnp.asarray(x0), jnp.asarray(F_prev)))
        assert np.max(np.abs(F[0] - u_ric)) < 1e-9 * max(1.0, np.max(np.abs(u_ric)))
        if not tracking:
            assert np.allclose(u_ric, -K0 @ x0, rtol=0, atol=1e-14)
        out = ctrl.output(None, _lq_context(r), jnp.asarray(x0), jnp.asarray(F))
        assert np.array_equal(np.asarray(out.f), F[0])  # output applies the first force of the stored plan


# --------------------------------------------------------------------------- the warm start
def test_warm_start_shifts_the_previous_plan():
    F = jnp.arange(12.0).reshape(6, 2)
    assert np.array_equal(np.asarray(warm_start(F, 1)), np.asarray(jnp.concatenate([F[1:], F[-1:]])))
    assert np.array_equal(np.asarray(warm_start(F, 2)), np.asarray(jnp.concatenate([F[2:], F[-1:], F[-1:]])))
    lim = jnp.array([3.0, 100.0])
    assert np.array_equal(np.asarray(warm_start(F, 1, -lim, lim))[:, 0], np.minimum(np.asarray(F[1:, 0].tolist()
                                                                                                + [10.0]), 3.0))


def test_plan_iterates_from_the_shifted_plan():
    """On the AUV-150 (a nonlinear model), one DDP iteration from the plan stored at the previous instant: the
    result is the iteration from that plan shifted by one control interval, not from the plan unshifted."""
    scn = load_scenario("depth")
    veh, ref = scn.vehicle, scn.reference
    Q, U = scn.cost_weights()
    ctrl = make_nmpc(Q, U, NMPCSettings(horizon=1.0, dt=0.1, iterations=1, q_scale=1e3), control_dt=0.2)
    assert ctrl.shift == 2 and ctrl.lookahead == (10, 0.1)
    ctx = context_at(veh, ref, ctrl, 3.0, k=30)
    x = scn.initial_state() + 0.05
    F_prev = 40.0 * jax.random.normal(jax.random.PRNGKey(0), (10, 5))
    fun = lambda y, f: nominal_derivative(veh, y, f)  # noqa: E731

    @jax.jit
    def pieces(x, F_prev):
        xd = jax.vmap(lambda j: ctx.ahead(j).x)(jnp.arange(11))
        it = lambda F0: solve(fun, x, F0, xd, ctrl.Q, U, ctrl.lo, ctrl.hi, 0.1, 1)[0]  # noqa: E731
        J = lambda F: horizon_cost(fun, x, F, xd, ctrl.Q, U, 0.1)  # noqa: E731
        F_new = ctrl.plan(veh, ctx, x, F_prev)
        return F_new, it(warm_start(F_prev, 2)), it(F_prev), J(F_new), J(warm_start(F_prev, 2))

    F_new, shifted, unshifted, J_new, J_start = (np.asarray(a) for a in pieces(x, F_prev))
    assert np.max(np.abs(F_new - shifted)) < 1e-9 * np.max(np.abs(shifted))
    assert np.max(np.abs(F_new - unshifted)) > 1e-3 * np.max(np.abs(unshifted))
    assert J_new < J_start  # the iteration lowered the horizon cost from its start


# --------------------------------------------------------------------------- the open-loop optimum
@pytest.mark.slow
def test_whole_run_horizon_recovers_the_open_loop_optimum():
    """Nominal plant on the MPC's own grid (dt = 0.1 s), horizon = the run (depth, 6 s, Q x 1e3; 6 s on the 0.1 s
    grid like tests/test_optimal.py's depth and heading optima, so the optimum's DDP pieces compile once per suite):

    - the first solve (t = 0, 10 iterations from zero forces) is the open-loop optimum: its J equals J*;
    - with the horizon shrinking to the run's end, the closed loop's J is within 1 % of J* (the principle of
      optimality: each solve's optimum is the tail of the previous one);
    - a receding horizon of the same length looks past the end, so its closed loop, a feasible history of the
      same problem, costs more than J* (measured: about 27 % more at 6 s).
    """
    q = 1e3
    scn = load_scenario("depth").replace(t_final=6.0, dt=0.1, uncertainty="none")
    opt = optimal(scn, q_scale=q, dt=0.1, closed_loop_check=False)
    assert opt.report.converged
    veh = scn.vehicle
    fun = lambda y, f: nominal_derivative(veh, y, f)  # noqa: E731
    Q, U = scn.cost_weights()
    x0 = scn.initial_state()
    J_of = lambda F: float(discrete_cost(fun, x0, jnp.asarray(F), jnp.asarray(opt.xd), q * Q, U, 0.1, 1))  # noqa: E731
    settings = NMPCSettings(horizon=6.0, dt=0.1, iterations=3, first_iterations=10, q_scale=q)
    ctrl = scn.replace(nmpc=settings).controller("nmpc")
    ctx = context_at(veh, scn.reference, ctrl, 0.0, k=0)
    F0 = jax.jit(lambda x: ctrl.plan(veh, ctx, x, ctrl.init(veh, x)))(x0)
    assert abs(J_of(F0) - opt.J) < 1e-8 * opt.J
    J = {}
    for shrinking in (True, False):
        r = simulate(scn.replace(nmpc=dataclasses.replace(settings, shrinking=shrinking)), "nmpc")
        J[shrinking] = J_of(np.asarray(r.outcome.records["f"])[:60])
    assert opt.J * (1 - 1e-9) <= J[True] <= 1.01 * opt.J, (J, opt.J)
    assert J[False] > 1.01 * opt.J, (J, opt.J)


# --------------------------------------------------------------------------- tracking the uncertain plant
@pytest.mark.parametrize("name", ["depth", "lawnmower_25x15"])
def test_tracks_the_uncertain_plant_and_trades_error_for_effort(name):
    """On the scenario's uncertain plant the NMPC does not diverge; a larger Q scale tracks closer at more effort
    (the trade Eq. 20 weighs), and at Q x 1e4 it holds the path within 0.5 m."""
    scn = load_scenario(name).replace(t_final=40.0)
    runs = {q: simulate(scn.replace(nmpc=NMPCSettings(q_scale=q)), "nmpc", record=False).metrics for q in (1e2, 1e4)}
    for m in runs.values():
        assert all(math.isfinite(v) for v in (m["effort"], m["path_error_avg_mm"], m["path_error_max_mm"]))
    assert runs[1e4]["path_error_avg_mm"] < runs[1e2]["path_error_avg_mm"]
    assert runs[1e4]["effort"] > runs[1e2]["effort"]
    assert runs[1e4]["path_error_max_mm"] < 500.0


def test_force_box_and_timing():
    """With a force_limit every applied force stays in the box; the timed run counts one solve per control
    instant (control interval = the MPC step 0.1 s by default, 0.01 s scenario steps)."""
    scn = load_scenario("depth").replace(t_final=2.0)
    lim = (8.0, 20.0, 2.0, 1.0, 20.0)  # unbounded, the dive's start asks up to ~15, 4 and 1.7 of inputs 0, 2, 3
    r, timing = timed_run(scn.replace(nmpc=NMPCSettings(horizon=1.0, q_scale=1e4, force_limit=lim)))
    f = np.asarray(r.outcome.records["f"])
    assert np.all(np.abs(f) <= np.asarray(lim) + 1e-12)
    for i in (0, 2, 3):  # the limits bind
        assert np.any(np.isclose(np.abs(f[:, i]), lim[i], rtol=1e-12)), i
    assert timing.solves == 20 and timing.per_solve_s > 0
    changed = np.any(f[1:] != f[:-1], axis=1)  # held between instants: a new force only every 10 steps
    assert not np.any(changed[np.arange(1, len(f)) % 10 != 0])


def test_batched_runs():
    """vmap: two Q scales in one batch (sim.batch.with_gains), each equal to its own single run."""
    from sosmc.sim.batch import scenario_batch
    from sosmc.sim.loop import closed_loop

    scn = load_scenario("depth").replace(t_final=1.0, nmpc=NMPCSettings(horizon=1.0))
    Q, _ = scn.cost_weights()
    Qs = jnp.stack([1e3 * Q, 1e4 * Q])
    res = scenario_batch(scn, "nmpc", gains=dict(Q=Qs))
    assert not res.failed.any()
    ctrl = scn.controller("nmpc")
    for i in range(2):
        single = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, ctrl.replace(Q=Qs[i]),
                             scn.initial_state(), dt=scn.dt, n_steps=scn.n_steps, control_every=10, record=False)
        assert np.allclose(res.x_final[i], np.asarray(single.x_final), rtol=1e-9, atol=1e-12)
        assert np.isclose(res.metrics["effort"][i], float(single.metrics["effort"]), rtol=1e-9)
    assert res.metrics["effort"][1] > res.metrics["effort"][0]


# --------------------------------------------------------------------------- the [nmpc] table's errors
BAD = [
    ("horizon = -1.0", "'nmpc.horizon' must be > 0"),
    ("dt = 0.0", "'nmpc.dt' must be > 0"),
    ("horizon = 5.0\ndt = 0.15", "'nmpc.horizon' = 5 must be a whole multiple of 'nmpc.dt' = 0.15"),
    ("horizon = 0.1\ndt = 0.2", "'nmpc.dt' = 0.2 s must be <= 'nmpc.horizon' = 0.1 s"),
    ("horizon = 300.0\ndt = 0.1", "at most 2000"),
    ("iterations = 0", "'nmpc.iterations' must be > 0"),
    ("iterations = 2.5", "'nmpc.iterations' must be a whole number"),
    ("iterations = 1000", "'nmpc.iterations' = 1000 must be <= 50"),
    ("first_iterations = 51", "'nmpc.first_iterations' = 51 must be <= 50"),
    ("q_scale = 0.0", "'nmpc.q_scale' must be > 0"),
    ("q_scale = \"big\"", "'nmpc.q_scale' must be a number"),
    ("force_limit = [1.0, 2.0]", "'nmpc.force_limit' must have 5 entries"),
    ("force_limit = [1.0, 2.0, -3.0, 1.0, 1.0]", "'nmpc.force_limit' entries must be > 0"),
    ("horizon_s = 5.0", "unknown key 'nmpc.horizon_s'"),
    ("shrinking = 1", "'nmpc.shrinking' must be true or false"),
    ("dt = 0.015\nhorizon = 0.3", "'nmpc.dt' = 0.015 must be a whole multiple of the scenario's 'dt' = 0.01"),
]


@pytest.mark.parametrize("table,needle", BAD)
def test_bad_nmpc_values_give_one_line_errors(tmp_path, table, needle):
    text = builtin_path("depth").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("[paper]", f"[nmpc]\n{table}\n\n[paper]"))
    assert_clean_error(invoke("run", path, "--controller", "nmpc", "--t-final", "1"), needle)


def test_the_loop_refuses_a_control_interval_the_plan_does_not_assume():
    from sosmc.errors import ConfigError
    from sosmc.sim.loop import closed_loop

    scn = load_scenario("depth").replace(t_final=1.0)
    with pytest.raises(ConfigError, match="control interval of 0.1 s"):
        closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("nmpc"), scn.initial_state(),
                    dt=scn.dt, n_steps=scn.n_steps, control_every=1, record=False)


def test_nmpc_table_round_trips(tmp_path):
    scn = load_scenario("depth").replace(nmpc=NMPCSettings(horizon=2.0, dt=0.2, iterations=4, first_iterations=7,
                                                           q_scale=30.0, force_limit=(1.0, 2.0, 3.0, 4.0, 5.0),
                                                           shrinking=True))
    scn.write(tmp_path / "s.toml")
    assert load_scenario(str(tmp_path / "s.toml")).nmpc == scn.nmpc
    assert load_scenario("depth").nmpc is None


def test_control_dt_must_be_a_multiple_of_the_mpc_step(tmp_path):
    text = builtin_path("depth").read_text().replace("dt = 0.01 ", "dt = 0.01\ncontrol_dt = 0.05 ")
    path = tmp_path / "cdt.toml"
    path.write_text(text)
    assert_clean_error(invoke("run", path, "--controller", "nmpc", "--t-final", "1"),
                       "'control_dt' = 0.05 must be a whole multiple of 'nmpc.dt' = 0.1")


def test_sosmc_run_prints_the_solve_time():
    res = invoke("run", "depth", "--controller", "nmpc", "--t-final", "1")
    assert res.exit_code == 0, res.output
    assert "NMPC: 10 solves" in res.output and "ms per solve" in res.output


def test_thruster_box_bounds_the_nmpc_under_thrusters():
    """With actuation = thrusters and no force_limit the NMPC's box is what the thrusters reach per input:
    for the AUV-150, X from 2 x 60 N astern to 2 x 120 N ahead, M from the vertical pair at 1.6 m."""
    scn = load_scenario("depth")
    ideal = scn.controller("nmpc")
    assert np.all(np.isinf(np.asarray(ideal.hi)))
    c = scn.replace(actuation="thrusters").controller("nmpc")
    X, M = scn.vehicle.inputs.index("X"), scn.vehicle.inputs.index("M")
    np.testing.assert_allclose([float(c.lo[X]), float(c.hi[X])], [-120.0, 240.0])
    np.testing.assert_allclose([float(c.lo[M]), float(c.hi[M])], [-2 * 1.6 * 90.0, 2 * 1.6 * 90.0])
