"""Physics and behaviour that can fail: the power balance of the Fossen model, RK4's order, the
zero-order hold of ``control_dt``, ``record_every`` decimation and the |theta| >= 89 deg stop.

Power balance (Fossen 2011, §6.6 / the passivity of Eq. 1): with kinetic energy
E = 1/2 nu' M nu (M = M_RB + M_A constant and symmetric) and the potential energy of weight and
buoyancy V(eta) = -W z_G + B z_B (z_G, z_B the NED depths of the centres of gravity and buoyancy),
the state equation M nu' + C(nu) nu + D(nu) nu + g(eta) = B f, eta' = J(eta) nu gives

    d/dt (E + V) = nu' B f - nu' D(nu) nu,

input power minus dissipated power: C(nu) does no work and g(eta) = grad V seen through J.
V is written out here from R(Theta)'s third row, not taken from the package.
"""

import math

import jax
import numpy as np
import pytest

import sosmc
from sosmc._jax import jnp
from sosmc.io.scenarios import load_scenario
from sosmc.model.plant import Uncertainty, nominal_derivative, nominal_forces, plant_derivative
from sosmc.sim.batch import simulate_batch
from sosmc.model.integrators import rk4


# --------------------------------------------------------------------------- power balance
def _heavy_offcentre(veh, free=(0, 1, 2, 3, 4, 5)):
    """The AUV-150 made 100 N heavy, with r_G and r_B off-centre, coupled added mass and linear + quadratic damping."""
    M_A = np.array(veh.M_A)
    M_A[0, 0] = 49.0
    M_A[3, 3] = 2.0
    M_A[1, 5] = M_A[5, 1] = 30.0   # Y_rdot = N_vdot
    M_A[2, 4] = M_A[4, 2] = -40.0  # Z_qdot = M_wdot
    D_L = np.diag([30.0, 80.0, 90.0, 15.0, 200.0, 180.0])
    D_L[1, 5] = D_L[5, 1] = 12.0
    D_L[2, 4] = D_L[4, 2] = -9.0
    full6 = free == (0, 1, 2, 3, 4, 5)
    r_G = [0.05, -0.02, 0.012] if full6 else [0.05, 0.0, 0.012]  # roll locked: y offsets would need phi'
    r_B = [-0.03, 0.01, -0.0496] if full6 else [-0.03, 0.0, -0.0496]
    B = jnp.eye(6) if full6 else veh.B
    return veh.replace(M_A=jnp.asarray(M_A), D_L=jnp.asarray(D_L), d_quad=jnp.array([120.0, 1224, 1224, 40, 2731, 2731]),
                       W=jnp.asarray(4806.9), B_f=jnp.asarray(4706.9), r_G=jnp.asarray(r_G), r_B=jnp.asarray(r_B),
                       B=B, free=free, inputs=veh.inputs if not full6 else ("X", "Y", "Z", "K", "M", "N"))


def _potential(veh, eta):
    """V(eta) = -W z_G + B z_B, z_. = z + (R(Theta) r_.)_3 with R's third row [-s(theta), c(theta)s(phi), c(theta)c(phi)]."""
    phi, theta = eta[3], eta[4]
    row3 = jnp.stack([-jnp.sin(theta), jnp.cos(theta) * jnp.sin(phi), jnp.cos(theta) * jnp.cos(phi)])
    return -veh.W * (eta[2] + row3 @ veh.r_G) + veh.B_f * (eta[2] + row3 @ veh.r_B)


def _dissipation(veh, nu, d_quad, smooth=False):
    """nu' D(nu) nu = nu' D_L nu + sum d_i |nu_i| nu_i^2 (|nu_i| -> nu_i tanh nu_i for the paper's D_mod), in NumPy."""
    nu = np.asarray(nu)
    mag = nu * np.tanh(nu) if smooth else np.abs(nu)
    return float(nu @ np.asarray(veh.D_L) @ nu + np.sum(np.asarray(d_quad) * mag * nu * nu))


def _balance(veh, x, f, xdot, d_quad, smooth=False):
    """(dE/dt + dV/dt, input power - dissipated power, scale) on the free DOFs of ``veh``."""
    n = veh.n_free
    nu_r, nu_dot_r, eta_dot_r = np.asarray(x[:n]), np.asarray(xdot[:n]), xdot[n:]
    M_r = np.asarray(veh.reduce_matrix(veh.M))
    eta = veh.expand(x[n:])
    dE = float(nu_r @ M_r @ nu_dot_r)
    dV = float(jax.jvp(lambda e: _potential(veh, e), (eta,), (veh.expand(eta_dot_r),))[1])
    nu = np.asarray(veh.expand(x[:n]))
    p_in = float(nu_r @ np.asarray(veh.B_r) @ np.asarray(f))
    p_diss = _dissipation(veh, nu, d_quad, smooth)
    return dE + dV, p_in - p_diss, abs(dE) + abs(dV) + abs(p_in) + abs(p_diss), p_diss


def _random_states(veh, count, seed):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        nu = rng.normal(scale=[1.0, 0.5, 0.5, 0.4, 0.3, 0.3])
        eta = np.concatenate([rng.normal(scale=5.0, size=3), rng.uniform(-1.2, 1.2, 3)])
        f = rng.normal(scale=[300.0, 300.0, 300.0, 50.0, 200.0, 200.0])
        yield (jnp.asarray(np.concatenate([nu[list(veh.free)], eta[list(veh.free)]])),
               jnp.asarray(f[: veh.B.shape[1]]))


@pytest.mark.parametrize("smooth", [False, True], ids=["D", "D_mod"])
def test_nominal_model_power_balance_input_minus_dissipation(auv150, smooth):
    """d(E + V)/dt = nu' B f - nu' D(nu) nu at random states of a heavy, off-centre 6-DOF vehicle (nominal model)."""
    veh = _heavy_offcentre(auv150)
    step = jax.jit(lambda x, f: nominal_derivative(veh, x, f, smooth))
    for x, f in _random_states(veh, 20, seed=1):
        lhs, rhs, scale, p_diss = _balance(veh, x, f, step(x, f), veh.d_quad, smooth)
        assert p_diss > 0  # D(nu) dissipates
        assert abs(lhs - rhs) <= 1e-10 * scale, (lhs, rhs)


def test_matrix_form_forces_do_the_same_work(auv150):
    """The matrix form n = C nu + D nu + g (plant.nominal_forces): nu'(B f - n) = nu' B f - nu' D nu - dV/dt."""
    veh = _heavy_offcentre(auv150)
    for x, f in _random_states(veh, 10, seed=2):
        nu, eta = x[:6], x[6:]
        work = float(nu @ (f - nominal_forces(veh, nu, eta)))
        eta_dot = sosmc.kinematics(eta, nu)
        dV = float(jax.jvp(lambda e: _potential(veh, e), (eta,), (eta_dot,))[1])
        want = float(nu @ f) - _dissipation(veh, nu, veh.d_quad) - dV
        assert abs(work - want) <= 1e-10 * (abs(work) + abs(dV) + abs(float(nu @ f)))


@pytest.mark.parametrize("extra_drag", [False, True], ids=["zero", "extra_quadratic_drag"])
def test_true_plant_power_balance(auv150, extra_drag):
    """The true plant with Uncertainty.zero() obeys the same balance; an extra quadratic drag dd dissipates with d + dd."""
    veh = _heavy_offcentre(auv150)
    unc = Uncertainty.zero()
    d_quad = np.asarray(veh.d_quad)
    if extra_drag:
        dd = np.array([50.0, 100.0, 0.0, 20.0, 300.0, 10.0])
        unc = unc.replace(d_quad=jnp.asarray(dd))
        d_quad = d_quad + dd
    step = jax.jit(lambda t, x, f: plant_derivative(veh, unc, t, x, f))
    for k, (x, f) in enumerate(_random_states(veh, 12, seed=3)):
        lhs, rhs, scale, _ = _balance(veh, x, f, step(0.1 * k, x, f), d_quad)
        assert abs(lhs - rhs) <= 1e-10 * scale, (lhs, rhs)


def test_locked_roll_auv150_power_balance(auv150):
    """The preset's reduced 5-DOF model (roll locked), made heavy with x offsets: the balance on the free DOFs."""
    veh = _heavy_offcentre(auv150, free=auv150.free)
    assert veh.free == (0, 1, 2, 4, 5)
    step = jax.jit(lambda x, f: nominal_derivative(veh, x, f))
    for x, f in _random_states(veh, 10, seed=4):
        lhs, rhs, scale, _ = _balance(veh, x, f, step(x, f), veh.d_quad)
        assert abs(lhs - rhs) <= 1e-10 * scale, (lhs, rhs)


def test_unforced_energy_decays_by_the_dissipated_work(auv150):
    """With f = 0 over 2 s of RK4: E + V falls monotonically and by the integral of nu' D nu (trapezoid, 1e-4)."""
    veh = _heavy_offcentre(auv150)
    h, N = 0.005, 400
    f = jnp.zeros(6)
    step = jax.jit(lambda y, t: rk4(lambda z, tt: plant_derivative(veh, Uncertainty.zero(), tt, z, f), y, h,
                                    (t, t + 0.5 * h, t + h)))
    x = jnp.asarray(np.concatenate([[1.0, -0.4, 0.3, 0.5, -0.2, 0.3], [0.0, 0.0, 5.0, 0.2, -0.3, 0.1]]))
    M = np.asarray(veh.M)
    H = lambda y: 0.5 * float(y[:6] @ M @ y[:6]) + float(_potential(veh, y[6:]))  # noqa: E731
    Hs, Ps = [H(x)], [_dissipation(veh, x[:6], veh.d_quad)]
    for k in range(N):
        x = step(x, k * h)
        Hs.append(H(x))
        Ps.append(_dissipation(veh, x[:6], veh.d_quad))
    Hs, Ps = np.array(Hs), np.array(Ps)
    assert np.all(np.diff(Hs) < 0)
    dissipated = h * (Ps.sum() - 0.5 * (Ps[0] + Ps[-1]))
    assert Hs[0] - Hs[-1] == pytest.approx(dissipated, rel=1e-4)
    E0 = Hs[0] - float(_potential(veh, jnp.asarray([0.0, 0.0, 5.0, 0.2, -0.3, 0.1])))
    assert Hs[0] - Hs[-1] > 0.2 * E0  # a substantial part of the initial kinetic energy is dissipated


# --------------------------------------------------------------------------- RK4
def _ode(y, t):
    """y0' = y0 (1 - y0) (logistic), y1' = -2 t y1^2: exact y0 = 1 / (1 + (1/a - 1) e^-t), y1 = 1 / (t^2 + 1/b)."""
    return jnp.stack([y[0] * (1.0 - y[0]), -2.0 * t * y[1] ** 2])


def _exact(t, a=0.2, b=0.8):
    return np.array([1.0 / (1.0 + (1.0 / a - 1.0) * math.exp(-t)), 1.0 / (t * t + 1.0 / b)])


def _integrate(h, T=2.0):
    n = int(round(T / h))
    step = jax.jit(lambda y, t: rk4(_ode, y, h, (t, t + 0.5 * h, t + h)))
    y = jnp.array([0.2, 0.8])
    for k in range(n):
        y = step(y, jnp.asarray(k * h))
    return np.asarray(y)


def test_rk4_global_error_is_fourth_order():
    """Halving h divides RK4's global error by ~2^4 = 16 on a smooth nonlinear, time-dependent ODE."""
    errs = [np.max(np.abs(_integrate(h) - _exact(2.0))) for h in (0.2, 0.1, 0.05)]
    assert errs[0] < 1e-3
    for e1, e2 in zip(errs, errs[1:]):
        assert 14.0 < e1 / e2 < 18.0, errs


def test_rk4_one_step_of_linear_ode_is_the_fourth_order_taylor_polynomial():
    """y' = A y: one step is exactly (I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24) y, on a pytree state."""
    A = np.array([[-0.3, 1.2], [-0.8, -0.1]])
    h = 0.37
    y0 = (jnp.array([0.4, -1.1]), jnp.asarray(2.0))
    z = jnp.zeros(())
    y1 = rk4(lambda y, _: (jnp.asarray(A) @ y[0], -0.5 * y[1]), y0, h, (z, z, z))
    Ah = A * h
    P = np.eye(2) + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    np.testing.assert_allclose(np.asarray(y1[0]), P @ np.asarray(y0[0]), rtol=1e-14, atol=1e-15)
    s = -0.5 * h
    assert float(y1[1]) == pytest.approx(2.0 * (1 + s + s**2 / 2 + s**3 / 6 + s**4 / 24), rel=1e-14)


@pytest.mark.parametrize("batched", [False, True])
def test_rk4_carrying_the_components_apart_is_the_same_step(batched):
    """``components=True`` (the vmapped loop's layout) changes where the stages keep the state, not the arithmetic:
    the same step on a pytree of a vector, a matrix, a scalar and an empty leaf, single or vmapped. To rounding
    (4 ulp): the two are two XLA programs, which may contract a * b + c into one multiply-add in different places."""
    A = jnp.asarray([[-0.3, 1.2, 0.1], [-0.8, -0.1, 0.4], [0.2, 0.0, -1.3]])

    def fun(y, t):
        v, M, s, e = y
        return jnp.sin(A @ v) * (1.0 + t), -M * s + t, jnp.tanh(v @ v), e

    y0 = (jnp.array([0.4, -1.1, 0.7]), jnp.arange(6.0).reshape(3, 2) / 7.0, jnp.asarray(2.0), ())
    stage_t = (jnp.asarray(0.3), jnp.asarray(0.3 + 0.185), jnp.asarray(0.67))
    steps = [jax.jit(lambda y, c=c: rk4(fun, y, 0.37, stage_t, components=c)) for c in (False, True)]
    if batched:
        ys = jax.tree_util.tree_map(lambda a: jnp.stack([a, 1.5 * a - 0.2, -a]), y0)
        steps = [jax.jit(jax.vmap(s)) for s in steps]
        y0 = ys
    plain, apart = (s(y0) for s in steps)
    assert jax.tree_util.tree_structure(apart) == jax.tree_util.tree_structure(plain)
    for a, b in zip(jax.tree_util.tree_leaves(apart), jax.tree_util.tree_leaves(plain)):
        assert a.shape == b.shape
        np.testing.assert_array_max_ulp(np.asarray(a), np.asarray(b), maxulp=4)


# --------------------------------------------------------------------------- the closed loop: ZOH, records, stop
SHORT = "lawnmower_25x15"


@pytest.fixture(scope="module")
def short_scn():
    return load_scenario(SHORT).replace(t_final=1.0)


@pytest.fixture(scope="module")
def every_step_smc(short_scn):
    return sosmc.simulate(short_scn, "smc")


def _records(run):
    return {k: np.asarray(v) for k, v in run.outcome.records.items()}


def test_control_dt_holds_the_force_for_k_steps(short_scn, every_step_smc):
    """control_dt = 5 dt: the recorded force is constant over each block of 5 steps and changes at multiples of 5."""
    k = 5
    scn = short_scn.replace(control_dt=k * short_scn.dt)
    run = sosmc.simulate(scn, "smc")
    f = _records(run)["f"][: scn.n_steps]
    assert f.shape[0] == scn.n_steps and scn.n_steps % k == 0
    blocks = f.reshape(-1, k, f.shape[1])
    np.testing.assert_array_equal(blocks, np.broadcast_to(blocks[:, :1], blocks.shape))
    jumps = np.max(np.abs(np.diff(blocks[:, 0], axis=0)), axis=1)
    assert np.all(jumps > 1e-6), "the force is re-sampled at every multiple of control_dt"
    # the first sample is the every-step controller at the same initial state
    np.testing.assert_allclose(f[0], _records(every_step_smc)["f"][0], rtol=1e-13)
    # the held force is the force the plant received: one RK4 step of the true plant from each recorded state
    x = _records(run)["x"]
    veh, unc, h = scn.vehicle, scn.plant_uncertainty(), scn.dt
    step = jax.jit(lambda y, ff, t: rk4(lambda z, tt: plant_derivative(veh, unc, tt, z, ff), y, h,
                                        (t, t + 0.5 * h, t + h)))
    for i in (0, 3, 4, 5, 47, 99):
        np.testing.assert_allclose(np.asarray(step(jnp.asarray(x[i]), jnp.asarray(f[i]), i * h)), x[i + 1],
                                   rtol=1e-10, atol=1e-12)
    # and holding changes the run: after the first block the trajectories part
    assert not np.allclose(x[k + 1:], _records(every_step_smc)["x"][k + 1:], rtol=1e-9, atol=1e-12)


def test_control_dt_equal_to_dt_is_the_every_step_run(short_scn, every_step_smc):
    """control_dt = dt samples the force at every step: the same states, forces and metrics as no control_dt."""
    run = sosmc.simulate(short_scn.replace(control_dt=short_scn.dt), "smc")
    a, b = _records(run), _records(every_step_smc)
    for key in ("x", "f"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=1e-12)
    assert run.metrics == pytest.approx(every_step_smc.metrics, rel=1e-12)


def test_record_every_keeps_every_kth_row_and_the_final_instant(short_scn):
    """record_every = 5 records rows 0, 5, ..., n_steps of the every-step run (states, forces, costate); same metrics."""
    full = sosmc.simulate(short_scn, "sosmc")
    dec = sosmc.simulate(short_scn, "sosmc", record_every=5)
    a, b = _records(full), _records(dec)
    n = short_scn.n_steps
    assert a["x"].shape[0] == n + 1 and b["x"].shape[0] == n // 5 + 1
    for key in ("x", "f", "P", "eta_d"):
        np.testing.assert_allclose(b[key], a[key][::5], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b["x"][-1], np.asarray(full.outcome.x_final), rtol=1e-12, atol=1e-12)
    assert dec.metrics == pytest.approx(full.metrics, rel=1e-12)


def _steep(scn):
    """Start at theta = 88 deg pitching up at 0.5 rad/s: theta crosses 89 deg within a few steps."""
    return scn.replace(t_final=1.0, attitude0_deg=(0.0, 88.0, 0.0), nu0=(0.0, 0.0, 0.0, 0.0, 0.5, 0.0))


def _theta_deg(veh, x):
    return np.degrees(np.asarray(x)[..., veh.n_free + veh.free.index(4)])


def test_pitch_past_89_deg_stops_the_run_with_a_named_cause():
    """|theta| >= 89 deg (J's singularity ahead) raises DivergenceError naming the time; the batch flags that run."""
    scn = _steep(load_scenario("depth"))
    with pytest.raises(sosmc.DivergenceError) as err:
        sosmc.simulate(scn, "smc")
    msg = str(err.value)
    assert "|theta| reached 89 deg" in msg
    # the batched engine: the same run fails at the same step, a level start beside it does not
    level = scn.replace(attitude0_deg=(0.0, 0.0, 0.0), nu0=(0.0,) * 6)
    x0 = np.stack([np.asarray(scn.initial_state()), np.asarray(level.initial_state())])
    res = simulate_batch(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller("smc"), x0, dt=scn.dt,
                         n_steps=scn.n_steps, batched=("x0",), mode="trajectory")
    assert res.failed.tolist() == [True, False]
    k = int(res.fail_step[0])
    assert res.fail_step[1] == -1 and 1 <= k < scn.n_steps
    assert f"t = {k * scn.dt:.2f} s" in msg
    assert np.isnan(res.metrics["effort"][0]) and np.isfinite(res.metrics["effort"][1])
    # the last valid state is below 89 deg; one more RK4 step with the recorded force crosses it
    veh, h = scn.vehicle, scn.dt
    assert abs(_theta_deg(veh, res.x_final[0])) < 89.0
    np.testing.assert_allclose(res.records["x"][0, k - 1], res.x_final[0], rtol=1e-13)
    f = jnp.asarray(res.records["f"][0, k - 1])
    t = (k - 1) * h
    unc = scn.plant_uncertainty()
    x_next = rk4(lambda z, tt: plant_derivative(veh, unc, tt, z, f), jnp.asarray(res.x_final[0]), h,
                 (t, t + 0.5 * h, t + h))
    assert abs(_theta_deg(veh, x_next)) >= 89.0
    assert all(abs(_theta_deg(veh, res.records["x"][0, i])) < 89.0 for i in range(k))
    # fail_step is the first step whose result crossed: a run ending one step earlier completes, at x_final
    assert k >= 2
    ok = sosmc.simulate(scn.replace(t_final=(k - 1) * h), "smc", record=False)
    np.testing.assert_allclose(np.asarray(ok.outcome.x_final), res.x_final[0], rtol=1e-12, atol=1e-14)
    with pytest.raises(sosmc.DivergenceError, match="reached 89 deg"):
        sosmc.simulate(scn.replace(t_final=k * h), "smc", record=False)
