"""PID (docs/control.md, "PID"): the closed form of its step response, anti-windup, the default rule, the paper's
scenarios, the realism conditions and the [pid] table's errors."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import sosmc
from clihelp import assert_clean_error, invoke
from sosmc.control.pid import PID
from sosmc.io.scenarios import PIDSettings, builtin_path, load_scenario
from sosmc.model.reference import depth_reference
from sosmc.sim.feedforward import Numerics
from sosmc.sim.loop import closed_loop

INF = float("inf")
EVERY_STAGE = Numerics("rk4", False, "exact")  # the controller (and its integrator) at every RK4 stage


def double_integrator_scenario(omega: float):
    """The AUV-150 stripped to m x'' = X in surge: no added mass, no damping, r_G = r_B = 0 (and W = B, so g = 0);
    at rest at x = -1 m on a constant reference eta_d = 0 (a unit step seen from the vehicle)."""
    scn = load_scenario("depth")
    veh = scn.vehicle.replace(M_A=jnp.zeros((6, 6)), D_L=jnp.zeros((6, 6)), d_quad=jnp.zeros(6), r_G=jnp.zeros(3),
                              r_B=jnp.zeros(3))
    return scn.replace(vehicle=veh, reference=depth_reference(0.0, 0.0, 0.0), position0=(-1.0, 0.0, 0.0),
                       t_final=12.0, uncertainty="none",
                       pid=PIDSettings(bandwidth=(omega,) * 6, integral_limit=(INF,) * 6))


@pytest.mark.parametrize("omega", [1.0, 0.7])
def test_step_response_is_the_triple_pole_closed_form_with_derivative_on_measurement(omega):
    """m x'' = -K_p (x - r) - K_i int (x - r) - K_d x' with K_p = 3 w^2 m, K_i = w^3 m, K_d = 3 w m:
    X/R = (3 w^2 s + w^3) / (s + w)^3 (the D term on the measurement adds no zero), so a unit step gives
    x(t) = 1 - e^{-wt} (1 + wt - w^2 t^2) (partial fractions: residues 1, -1, -w, 2 w^2). Here x starts at -1
    on r = 0, so x(t) - 0 = -e^{-wt} (1 + wt - w^2 t^2)."""
    scn = double_integrator_scenario(omega)
    veh, ctrl = scn.vehicle, scn.controller("pid")
    m = float(veh.mass)
    np.testing.assert_allclose(np.asarray(ctrl.Kp)[0], 3 * omega**2 * m, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(ctrl.Ki)[0], omega**3 * m, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(ctrl.Kd)[0], 3 * omega * m, rtol=1e-12)
    dt = 0.01
    out = closed_loop(veh, scn.plant_uncertainty("none"), scn.reference, ctrl, scn.initial_state(), dt=dt, n_steps=scn.n_steps,
                      numerics=EVERY_STAGE)
    n = veh.n_free
    x = np.asarray(out.records["x"])[:, n]
    t = np.arange(x.shape[0]) * dt
    closed = -np.exp(-omega * t) * (1 + omega * t - (omega * t) ** 2)
    np.testing.assert_allclose(x, closed, atol=1e-6)
    # the textbook form (D on the error) would be x = -e^{-wt}(1 + wt + w^2 t^2 / 2): not this loop's response
    textbook = -np.exp(-omega * t) * (1 + omega * t + (omega * t) ** 2 / 2)
    assert np.max(np.abs(x - textbook)) > 0.1
    # the other DOFs stay at rest
    assert np.max(np.abs(np.asarray(out.records["x"])[:, n + 1:])) < 1e-12


def windup_run(limit):
    """A 5 m heave step on the thrusters (180 N of heave against a demand of kN: saturated for seconds)."""
    scn = load_scenario("depth").replace(reference=depth_reference(0.0, 0.0, 0.0), position0=(0.0, 0.0, -5.0),
                                         t_final=80.0, actuation="thrusters",
                                         pid=PIDSettings(integral_limit=(limit,) * 6))
    r = sosmc.simulate(scn, "pid")
    n = scn.vehicle.n_free
    return scn, np.asarray(r.outcome.records["x"])[:, n + 2], np.asarray(r.outcome.records["sigma"])[:, 2], r


def test_clamped_integrator_stays_at_its_bound_and_removes_the_windup_overshoot():
    _, z_free, _, r_free = windup_run(INF)
    scn, z_clamp, integ, r_clamp = windup_run(20.0)
    assert r_free.metrics["saturated_share"] > 0.05 and r_clamp.metrics["saturated_share"] > 0.05
    z_max = float(np.asarray(scn.controller("pid").z_max)[2])
    np.testing.assert_allclose(z_max, 20.0 / float(np.asarray(scn.controller("pid").Ki)[2]), rtol=1e-12)
    # the integrator reaches its bound, stays there while saturated, and never goes beyond it
    assert np.max(np.abs(integ)) <= z_max * (1 + 1e-12)
    at_bound = np.isclose(np.abs(integ), z_max, rtol=1e-9)
    assert at_bound.sum() * 0.01 > 1.0  # held at the clamp for more than a second
    # the unclamped integrator winds far beyond: the overshoot past z = 0 (the step's target) is metres
    overshoot_free, overshoot_clamp = z_free.max(), z_clamp.max()
    assert overshoot_free > 1.0
    assert overshoot_clamp < 0.1 * overshoot_free
    # and the clamped loop recovers: the heave error at the end is below 1 % of the 5 m step
    assert abs(z_clamp[-1]) < 0.05


def test_default_gains_follow_the_pole_placement_rule_by_hand():
    """depth: omega = 1 rad/s (S1 = S2 = I); pitch m = I_y + M_q = 632 + 1204 kg m^2, k = W (z_G - z_B) =
    4806.9 (0.012 + 0.0496) N m; surge m = 490 + 49 kg, d = 2 * 120 |u0| with u0 the reference's surge speed
    u_d = 0.25 cos 20 deg - 0.09 sin 20 deg (constant pitch: u_d constant)."""
    scn = load_scenario("depth")
    ctrl = scn.controller("pid")
    Kp, Ki, Kd = (np.asarray(g) for g in (ctrl.Kp, ctrl.Ki, ctrl.Kd))
    pitch = scn.vehicle.free.index(4)
    m, k = 632.0 + 1204.0, 4806.9 * (0.012 + 0.0496)
    np.testing.assert_allclose([Kp[pitch], Ki[pitch], Kd[pitch]], [3 * m - k, m, 3 * m], rtol=1e-9)
    u0 = 0.25 * math.cos(math.radians(20)) - 0.09 * math.sin(math.radians(20))
    m, d = 539.0, 240.0 * u0
    np.testing.assert_allclose([Kp[0], Ki[0], Kd[0]], [3 * m, m, 3 * m - d], rtol=1e-9)
    # default integral bound: 0.25 W on the forces, W |r_G - r_B| on the moments
    np.testing.assert_allclose(np.asarray(ctrl.limit), [0.25 * 4806.9] * 3 + [4806.9 * 0.0616] * 2, rtol=1e-9)


def test_default_bandwidth_is_the_sliding_surface_pole():
    """S2 = 2 S1: the surface's pole is 2 rad/s, so K_i = 8 m, K_p = 12 m - k, K_d = 6 m - d."""
    scn = load_scenario("heading")
    scn = scn.replace(gains=scn.gains.__class__(**{**scn.gains.__dict__, "S2": 2.0 * scn.gains.S1}))
    base = load_scenario("heading").controller("pid")
    ctrl = scn.controller("pid")
    np.testing.assert_allclose(np.asarray(ctrl.Ki), 8 * np.asarray(base.Ki), rtol=1e-12)
    yaw = scn.vehicle.free.index(5)
    np.testing.assert_allclose(np.asarray(ctrl.Kd)[yaw], 2 * np.asarray(base.Kd)[yaw], rtol=1e-12)


def test_feedforward_adds_damping_and_restoring_terms():
    """On the reference with zero error and zero integrator, f = B^-1 [D(nu_d) nu_d + g(eta)] exactly."""
    from sosmc.sim.loop import context_at

    scn = load_scenario("depth").replace(pid=PIDSettings(feedforward=True))
    veh, ctrl = scn.vehicle, scn.controller("pid")
    ctx = context_at(veh, scn.reference, ctrl, 10.0)
    x = ctx.rp.x
    u = ctrl.output(veh, ctx, x, ctrl.init(veh, x))
    nu_d, eta = veh.expand(ctx.rp.nu), veh.expand(ctx.rp.eta)
    tau = veh.reduce(veh.D(nu_d) @ nu_d + veh.g(eta))
    np.testing.assert_allclose(np.asarray(veh.B_r @ u.f), np.asarray(tau), atol=1e-10)
    assert float(jnp.abs(u.f).max()) > 1.0  # pitch 20 deg: the restoring moment ~ 101 N m


@pytest.mark.parametrize("name", ["depth", "heading", "lawnmower_25x15"])
def test_pid_tracks_the_paper_scenarios(name):
    """No divergence; the transient decays: the path error at the end is below 10 % of its maximum."""
    scn = load_scenario(name)
    r = sosmc.simulate(scn, "pid", record_every=10)
    veh = scn.vehicle
    n = veh.n_free
    x, eta_d = np.asarray(r.outcome.records["x"]), np.asarray(r.outcome.records["eta_d"])
    path = np.linalg.norm(x[:, n:n + 3] - eta_d[:, :3], axis=1)
    assert not bool(r.outcome.failed)
    assert np.isfinite(r.metrics["effort"])
    assert path[-1] < 0.1 * path.max()
    att = np.abs(x[:, n + 3:] - eta_d[:, 3:])  # pitch, yaw
    assert np.all(att[-1] < 0.1 * np.maximum(att.max(axis=0), 1e-3))


def test_pid_runs_under_thrusters_current_and_sensors():
    from sosmc.io.conditions import CurrentSpec, SensorSpec

    scn = load_scenario("heading").replace(
        actuation="thrusters", t_final=20.0, current=CurrentSpec(velocity=(0.1, 0.05, 0.0)),
        sensors=SensorSpec(dt=0.1, velocity_sigma=(0.01,) * 6, pose_sigma=(0.02, 0.02, 0.02, 0.1, 0.1, 0.1)))
    r = sosmc.simulate(scn, "pid", record=False)
    assert np.isfinite(r.metrics["effort"]) and np.isfinite(r.metrics["energy_Wh"])
    assert r.metrics["path_error_avg_mm"] < 1e3


def test_sosmc_run_with_pid_prints_metrics():
    res = invoke("run", "heading", "--controller", "pid", "--t-final", "5")
    assert res.exit_code == 0, res.output
    assert "PID" in res.output and "path_error_avg_mm" in res.output


def _scenario_with_pid(tmp_path, pid_lines):
    text = builtin_path("heading").read_text() + "\n[pid]\n" + pid_lines + "\n"
    path = tmp_path / "scn.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "lines,needle",
    [
        ("bandwidth = 0.0", "'pid.bandwidth' entries must be > 0"),
        ("bandwidth = [1.0, 2.0]", "'pid.bandwidth' must have 6 entries"),
        ("bandwidth = 0.01", "'pid.bandwidth' = 0.01 rad/s gives K_d = 3 omega m - d"),
        ("kp = [1.0, 1.0, -1.0, 0.0, 1.0, 1.0]", "'pid.kp' entries must be >= 0"),
        ("ki = 'x'", "'pid.ki' must be a list of numbers"),
        ("kd = [1.0, 1.0]", "'pid.kd' must have 6 entries"),
        ("integral_limit = 0.0", "'pid.integral_limit' entries must be > 0"),
        ("integral_limit = [1.0, 2.0]", "'pid.integral_limit' must be a number or 6 numbers"),
        ("feedforward = 1", "'pid.feedforward' must be true or false"),
        ("speed = -0.5", "'pid.speed' must be >= 0"),
        ("speed = 1e300", "linearised at 1e+300 m/s); use a bandwidth > "),
        ("speed = 1e300", "or a smaller 'pid.speed' (the damping d grows with it)"),
        ("kpp = 1.0", "unknown key 'pid.kpp'"),
        ("bandwidth = 1e300", "the PID's K_p in surge (X) overflows (not a finite number) at the bandwidth 1e+300 "
                              "rad/s; use a smaller 'pid.bandwidth'"),
        ("bandwidth = 1e120", "the PID's K_i in surge (X) overflows"),
    ],
)
@pytest.mark.filterwarnings("error::RuntimeWarning")  # numpy's overflow warnings were printed above the error
def test_bad_pid_values_give_one_line_errors(tmp_path, lines, needle):
    assert_clean_error(invoke("run", _scenario_with_pid(tmp_path, lines), "--controller", "pid"), needle)


def test_pid_table_round_trips_and_is_used(tmp_path):
    path = _scenario_with_pid(tmp_path, "bandwidth = 0.5\nintegral_limit = [100.0, 100.0, 100.0, inf, 50.0, 50.0]\n"
                                        "feedforward = true\nspeed = 0.3")
    scn = load_scenario(str(path))
    ctrl = scn.controller("pid")
    assert isinstance(ctrl, PID) and ctrl.feedforward
    again = load_scenario(str(path)).replace()
    (tmp_path / "out.toml").write_text(scn.to_toml())
    back = load_scenario(str(tmp_path / "out.toml"))
    assert back.pid == scn.pid == again.pid
    np.testing.assert_allclose(np.asarray(back.controller("pid").Kp), np.asarray(ctrl.Kp))


# --------------------------------------------------------------------------- the frontier's PID family
def test_pid_sweep_is_one_vmap_equal_to_single_runs_and_scale_1_is_the_default():
    from sosmc.studies.frontier import pid_sweep

    # 6 s at dt = 0.05 s and the scales (0.5, 1, 2): the sweep test_pid_frontier_with_its_gap runs, one compilation
    scn = load_scenario("heading").replace(t_final=6.0)
    rows = pid_sweep(scn, (0.5, 1.0, 2.0), dt=0.05)
    one = sosmc.simulate(scn, "pid", dt=0.05, record=False)
    assert np.isclose(rows[1]["effort"], one.metrics["effort"], rtol=1e-10)
    assert np.isclose(rows[1]["path_error_avg_mm"], one.metrics["path_error_avg_mm"], rtol=1e-9)
    # twice the bandwidth: the rule's gains at 2 omega, a stiffer loop that tracks closer with more effort
    fast = scn.pid_controller(bandwidth_scale=2.0)
    m, d, k = sosmc.control.linear_model(scn.vehicle, scn.default_pid_speed())
    np.testing.assert_allclose(np.asarray(fast.Ki), 8.0 * m, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(fast.Kd), 6.0 * m - d, rtol=1e-12)
    assert rows[2]["path_error_rms_mm"] < rows[1]["path_error_rms_mm"] < rows[0]["path_error_rms_mm"]
    assert rows[2]["effort"] > rows[1]["effort"] > rows[0]["effort"]


@pytest.mark.parametrize(
    "args,needle",
    [
        (("--controllers", "nmpc", "--nmpc-scales", "0,1"), "--nmpc-scales must be > 0"),
        (("--controllers", "smc,lqr"), "unknown controller 'lqr' in --controllers"),
        (("--controllers", "pid", "--bandwidth-scales", "0,1"), "--bandwidth-scales must be > 0"),
        (("--controllers", "pid", "--bandwidth-scales", "0.001"), "--bandwidth-scales: 'pid.bandwidth' = 0.001"),
    ],
)
def test_frontier_controllers_errors(tmp_path, args, needle):
    res = invoke("frontier", "heading", "--out", tmp_path / "f", "--q-scales", "1", "--no-tune", *args)
    assert_clean_error(res, needle)


@pytest.mark.slow
def test_pid_frontier_with_its_gap(tmp_path):
    from sosmc.studies.frontier import frontier
    from sosmc.io.frontier import figure

    scn = load_scenario("heading").replace(t_final=6.0)
    res = frontier(scn, dt=0.05, controllers=("smc", "pid"), lambda_scales=(1.0,), bandwidth_scales=(0.5, 1.0, 2.0),
                   q_scales=(1.0, 1e4), opt_maxiter=40)
    fams = set(res.table.family)
    assert {"smc", "pid", "pid_nominal", "optimal"} <= fams and not any(f.startswith("sosmc") for f in fams)
    assert "pid" in res.gaps and "pid_nominal" in res.gaps
    from sosmc.studies.frontier import efficiency_gap

    pid, opt = res.table[res.table.family == "pid"], res.table[res.table.family == "optimal"]
    one = pid[np.isclose(pid.scale, 1.0)].iloc[0]
    want = efficiency_gap(one.effort, one.path_error_rms_mm, opt.path_error_rms_mm, opt.effort)
    assert np.isclose(res.gaps["pid"], want, equal_nan=True)
    print("PID frontier:", pid[["scale", "effort", "path_error_rms_mm", "efficiency_gap"]].to_string(),
          "gaps:", res.gaps)
    figure(res, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000
