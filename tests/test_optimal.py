"""The optimum (docs/studies.md): discrete adjoint vs finite differences, LQ vs Riccati (L-BFGS, DDP), DDP stationary, J* <= J_SMC."""

from types import SimpleNamespace

import jax
import numpy as np
import pytest
import scipy.linalg

import sosmc  # noqa: F401  (float64)
from sosmc._jax import jnp
from sosmc.studies.optimal import DDP, ddp_solver, discrete_cost, lbfgs, optimal, rollout, stabilised_rollout
from sosmc.model.plant import nominal_derivative
from sosmc.model.reference import reference_point
from sosmc.io.scenarios import load_scenario


def _short(name, t_final):
    return load_scenario(name).replace(t_final=t_final)


def test_adjoint_gradient_matches_finite_differences():
    scn = _short("lawnmower_25x15", 2.0)
    veh, ref = scn.vehicle, scn.reference
    dt, every = 0.05, 2
    K = 20
    t = np.arange(K * every + 1) * dt
    xd = jax.vmap(lambda tt: reference_point(veh, ref, tt).x)(jnp.asarray(t))
    ctrl = scn.controller("smc")
    Q, U = scn.cost_weights()
    fun = lambda x, f: nominal_derivative(veh, x, f)  # noqa: E731
    x0 = scn.initial_state() + 0.01
    F = jax.random.normal(jax.random.PRNGKey(0), (K, 5)) * 50.0
    J = jax.jit(lambda F: discrete_cost(fun, x0, F, xd, Q, U, dt, every))
    g = np.asarray(jax.jit(jax.grad(J))(F))
    rng = np.random.default_rng(1)
    for _ in range(3):
        d = rng.standard_normal(F.shape)
        eps = 1e-3
        fd = (float(J(F + eps * d)) - float(J(F - eps * d))) / (2 * eps)
        assert np.isclose(np.sum(g * d), fd, rtol=1e-7, atol=1e-9)
    # componentwise on a few entries, and through the SMC-stabilised coordinates too
    for (k, i) in [(0, 0), (7, 4), (19, 2)]:
        e = np.zeros(F.shape)
        e[k, i] = 1.0
        fd = (float(J(F + 1e-3 * e)) - float(J(F - 1e-3 * e))) / 2e-3
        assert np.isclose(g[k, i], fd, rtol=1e-6, atol=1e-8)
    rps = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(K) * dt * every)
    fb = lambda x, k: sosmc.smc_force(veh, ctrl, x, jax.tree_util.tree_map(lambda a: a[k], rps)).f  # noqa: E731

    @jax.jit
    def Jv(V):
        xs, Fv = stabilised_rollout(fun, fb, x0, V, dt, every)
        e = xs - xd
        return jnp.sum(e * e) + jnp.sum(Fv * Fv) * 1e-4

    V = F * 0.1
    gv = np.asarray(jax.jit(jax.grad(Jv))(V))
    d = rng.standard_normal(V.shape)
    fd = (float(Jv(V + 1e-3 * d)) - float(Jv(V - 1e-3 * d))) / 2e-3
    assert np.isclose(np.sum(gv * d), fd, rtol=1e-6)


def _lq_problem():
    """A damped 2-mass chain: x = [p1, p2, v1, v2], u = forces on both masses."""
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-2.0, 1.0, -0.3, 0.0], [1.0, -1.0, 0.0, -0.2]])
    B = np.array([[0, 0], [0, 0], [1.0, 0.0], [0.0, 0.5]])
    Q = np.diag([4.0, 2.0, 0.5, 0.5])
    U = np.diag([1.0, 2.0])
    return A, B, Q, U


def _rk4_discrete(A, B, h):
    """x_{k+1} = Phi x_k + Gamma u_k: RK4 with u held, applied to x' = Ax + Bu (exact for this scheme)."""
    n = A.shape[0]
    I = np.eye(n)
    Ah = A * h
    Phi = I + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    Gam = h * (I + Ah / 2 + Ah @ Ah / 6 + Ah @ Ah @ Ah / 24) @ B
    return Phi, Gam


def _riccati_tracking(Phi, Gam, Q, U, h, r, x0):
    """Finite-horizon discrete LQ tracking by the backward Riccati recursion; trapezoidal state weights."""
    N = r.shape[0] - 1
    w = np.full(N + 1, h)
    w[0] = w[-1] = h / 2
    R = h * U
    P = w[N] * Q
    p = w[N] * Q @ r[N]
    Ks, ks = [None] * N, [None] * N
    for k in range(N - 1, -1, -1):
        S = R + Gam.T @ P @ Gam
        K = np.linalg.solve(S, Gam.T @ P @ Phi)
        kff = np.linalg.solve(S, Gam.T @ p)
        Ks[k], ks[k] = K, kff
        Acl = Phi - Gam @ K
        p = w[k] * Q @ r[k] + Acl.T @ p
        P = w[k] * Q + Phi.T @ P @ Phi - Phi.T @ P @ Gam @ K
    x = x0.copy()
    us = []
    for k in range(N):
        u = -Ks[k] @ x + ks[k]
        us.append(u)
        x = Phi @ x + Gam @ u
    return np.array(us)


def _lq_tracking():
    """The LQ tracking test problem on 200 steps of 0.05 s, and its Riccati solution."""
    A, B, Q, U = _lq_problem()
    h, N = 0.05, 200
    t = np.arange(N + 1) * h
    r = np.stack([np.sin(0.5 * t), 0.5 * np.cos(0.3 * t), 0.5 * np.cos(0.5 * t), -0.15 * np.sin(0.3 * t)], 1)
    x0 = np.array([0.3, -0.2, 0.0, 0.1])
    fun = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u  # noqa: E731
    Phi, Gam = _rk4_discrete(A, B, h)
    return SimpleNamespace(Q=Q, U=U, h=h, N=N, r=r, x0=x0, fun=fun, Phi=Phi, Gam=Gam,
                           u_ric=_riccati_tracking(Phi, Gam, Q, U, h, r, x0))


def test_lq_tracking_matches_riccati():
    lq = _lq_tracking()
    cost = lambda z: discrete_cost(lq.fun, jnp.asarray(lq.x0), z, jnp.asarray(lq.r), jnp.asarray(lq.Q),  # noqa: E731
                                   jnp.asarray(lq.U), lq.h, 1)
    u_opt, rep = lbfgs(jax.jit(jax.value_and_grad(cost)), np.zeros((lq.N, 2)), rel_gtol=1e-10, maxiter=3000)
    assert rep.converged
    assert np.max(np.abs(u_opt - lq.u_ric)) < 1e-5 * max(1.0, np.max(np.abs(lq.u_ric)))
    # the rollout really is x_{k+1} = Phi x_k + Gamma u_k
    xs = np.asarray(rollout(lq.fun, jnp.asarray(lq.x0), jnp.asarray(lq.u_ric), lq.h, 1))
    assert np.allclose(xs[1], lq.Phi @ lq.x0 + lq.Gam @ lq.u_ric[0], atol=1e-13)


def test_ddp_on_lq_tracking_is_the_riccati_solution_in_one_step():
    """Linear dynamics, quadratic cost: one DDP step is exact (the backward pass *is* the Riccati recursion)."""
    lq = _lq_tracking()
    N = lq.N
    u_ddp, rep = DDP(lq.fun, lq.h, 1).solve(lq.x0, np.zeros((N, 2)), lq.r, lq.Q, lq.U, maxiter=10)
    assert rep.converged and rep.iterations == 1  # one Newton step, then the decrement certifies it
    assert np.max(np.abs(u_ddp - lq.u_ric)) < 1e-10 * max(1.0, np.max(np.abs(lq.u_ric)))
    assert rep.grad_norm < 1e-9 * rep.grad_norm0
    # with the force held over two RK4 steps, the result is still the exact discrete optimum
    u2, rep2 = DDP(lq.fun, lq.h, 2).solve(lq.x0, np.zeros((N // 2, 2)), lq.r, lq.Q, lq.U, maxiter=10)
    cost2 = jax.jit(jax.value_and_grad(lambda z: discrete_cost(lq.fun, jnp.asarray(lq.x0), z, jnp.asarray(lq.r),
                                                                 jnp.asarray(lq.Q), jnp.asarray(lq.U), lq.h, 2)))
    u_lb, rep_lb = lbfgs(cost2, np.zeros((N // 2, 2)), rel_gtol=1e-11, maxiter=3000)
    assert rep2.converged and rep2.iterations == 1
    assert np.max(np.abs(u2 - u_lb)) < 1e-6 * max(1.0, np.max(np.abs(u_lb)))
    assert rep2.J <= rep_lb.J + 1e-12 * abs(rep_lb.J)


def test_lq_regulator_matches_algebraic_riccati_mid_horizon():
    """Far from both ends the finite-horizon optimum is the stationary LQR u = -K x (scipy's DARE)."""
    A, B, Q, U = _lq_problem()
    h, N = 0.05, 400
    x0 = np.array([1.0, -0.5, 0.2, 0.0])
    fun = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u  # noqa: E731
    r = np.zeros((N + 1, 4))
    cost = lambda z: discrete_cost(fun, jnp.asarray(x0), z, jnp.asarray(r), jnp.asarray(Q), jnp.asarray(U), h, 1)  # noqa: E731
    u_opt, rep = lbfgs(jax.jit(jax.value_and_grad(cost)), np.zeros((N, 2)), rel_gtol=1e-11, maxiter=5000)
    Phi, Gam = _rk4_discrete(A, B, h)
    P = scipy.linalg.solve_discrete_are(Phi, Gam, h * Q, h * U)
    K = np.linalg.solve(h * U + Gam.T @ P @ Gam, Gam.T @ P @ Phi)
    xs = np.asarray(rollout(fun, jnp.asarray(x0), jnp.asarray(u_opt), h, 1))
    for k in (50, 100, 150):
        u_lqr = -K @ xs[k]
        assert np.allclose(u_opt[k], u_lqr, atol=1e-6 + 1e-4 * np.abs(u_lqr).max())


def test_ddp_optimum_converges_to_the_continuous_time_lq_optimum():
    """As h -> 0 the package's discrete optimum (DDP on RK4 rollouts, zero-order-hold inputs) tends to the
    continuous-time finite-horizon LQ optimum u = -U^-1 B' P(t) x, P from the Riccati differential equation
    (scipy's solve_ivp): J* at second order in h, the feedback at the sample instants at first order (the
    held input acts half a step late) and at the interval midpoints at second order."""
    from scipy.integrate import solve_ivp

    A, B, Q, U = _lq_problem()
    T = 4.0
    x0 = np.array([1.0, -0.5, 0.2, 0.0])
    fun = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u  # noqa: E731
    Ui = np.linalg.inv(U)

    def riccati(_t, p):
        P = p.reshape(4, 4)
        return (-(A.T @ P + P @ A - P @ B @ Ui @ B.T @ P + Q)).ravel()

    sol = solve_ivp(riccati, (T, 0.0), np.zeros(16), rtol=1e-12, atol=1e-14, dense_output=True)
    K = lambda t: Ui @ B.T @ sol.sol(t).reshape(4, 4)  # noqa: E731
    J_c = 0.5 * x0 @ sol.sol(0.0).reshape(4, 4) @ x0
    dJ, e_start, e_mid = [], [], []
    for h in (0.04, 0.02, 0.01):
        N = int(round(T / h))
        u, rep = DDP(fun, h, 1).solve(x0, np.zeros((N, 2)), np.zeros((N + 1, 4)), Q, U, maxiter=10)
        assert rep.converged
        xs = np.asarray(rollout(fun, jnp.asarray(x0), jnp.asarray(u), h, 1))
        dJ.append(abs(rep.J - J_c))
        e_start.append(max(np.max(np.abs(u[k] + K(k * h) @ xs[k])) for k in range(N)))
        e_mid.append(max(np.max(np.abs(u[k] + K((k + 0.5) * h) @ (0.5 * (xs[k] + xs[k + 1])))) for k in range(N)))
    assert dJ[0] < 1e-3 * J_c and e_start[0] < 0.1 * np.abs(u).max()
    for a, b in zip(dJ, dJ[1:]):
        assert 3.6 < a / b < 4.4, dJ
    for a, b in zip(e_start, e_start[1:]):
        assert 1.8 < a / b < 2.2, e_start
    for a, b in zip(e_mid, e_mid[1:]):
        assert 3.5 < a / b < 4.5, e_mid


@pytest.mark.slow
def test_ddp_reaches_a_stationary_point_below_smc():
    """Short lawn-mower horizon: DDP stops at a point where the exact adjoint gradient vanishes, below J_SMC."""
    scn = _short("lawnmower_25x15", 6.0)  # 6 s like the heading test below: the same compiled DDP pieces
    res = optimal(scn, dt=0.1, control_dt=0.1, closed_loop_check=False)
    rep = res.report
    assert rep.method == "ddp" and rep.converged
    assert res.J < res.J_smc
    assert rep.grad_norm < 1e-8 * rep.grad_norm0      # |dJ/df| by reverse-mode AD, independent of the DDP pass
    assert rep.grad_norm_v < 1e-8 * rep.grad_norm_v0  # the same through the SMC-stabilised rollout
    assert rep.decrement <= 1e-13 * res.J
    # the reported J is the discrete J of the returned open-loop history, recomputed here
    Q, U = scn.cost_weights()
    J = ddp_solver(scn).cost(scn.initial_state(), jnp.asarray(res.F), jnp.asarray(res.xd), Q, U)
    assert np.isclose(float(J), res.J, rtol=1e-13)
    # and no direction does better: J rises along random perturbations of the optimum, evenly both ways
    rng = np.random.default_rng(0)
    for _ in range(2):
        d = rng.standard_normal(res.F.shape)
        d *= 1.0 / np.linalg.norm(d)
        Jp, Jm = (float(ddp_solver(scn).cost(scn.initial_state(), jnp.asarray(res.F + sgn * d), jnp.asarray(res.xd),
                                             Q, U)) for sgn in (1.0, -1.0))
        assert Jp > res.J and Jm > res.J
        assert abs(Jp - Jm) < 1e-6 * (Jp + Jm - 2 * res.J)  # the odd (gradient) part is nil next to the curvature


@pytest.mark.slow
def test_optimum_not_worse_than_smc_and_tracked_on_plant():
    scn = _short("depth", 6.0)  # 6 s on the 0.1 s grid: the DDP compiled for the two tests above serves
    res = optimal(scn, dt=0.1, control_dt=0.1)
    assert res.report.converged
    assert res.J <= res.J_smc
    assert res.J < 0.9 * res.J_smc  # the SMC history is far from stationary: a real decrease
    assert res.report.grad_norm < 1e-8 * res.report.grad_norm0
    cl = res.closed_loop_metrics
    assert np.isfinite(cl["effort"]) and cl["effort"] > 0
    # nominal trajectory and the closed-loop one on the uncertain plant stay close (SMC feedback)
    assert abs(cl["path_error_rms_mm"] - res.nominal_metrics["path_error_rms_mm"]) < 0.2 * res.nominal_metrics[
        "path_error_rms_mm"] + 5.0


@pytest.mark.slow
def test_optimum_on_nominal_plant_replays_exactly():
    scn = _short("heading", 6.0)
    res = optimal(scn, dt=0.1, control_dt=0.1, closed_loop_check=False)
    from sosmc.studies.optimal import closed_loop_tracking

    cl = closed_loop_tracking(scn, res, uncertainty="none")
    # on the nominal plant the feedback on the residual is zero: same effort and errors
    assert np.isclose(cl["effort"], res.nominal_metrics["effort"], rtol=1e-9)
    assert np.isclose(cl["path_error_rms_mm"], res.nominal_metrics["path_error_rms_mm"], rtol=1e-9, atol=1e-9)


def test_cli_optimal_bad_method_exit_2():
    from typer.testing import CliRunner

    from sosmc.cli import app

    for args, needle in ((["--method", "newton"], "--method"), (["--polish", "10"], "--polish"),
                         (["--method", "lbfgs", "--maxiter", "0"], "--maxiter")):
        r = CliRunner().invoke(app, ["optimal", "depth", *args])
        assert r.exit_code == 2, r.output
        lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.output
    r = CliRunner().invoke(app, ["frontier", "depth", "--opt-method", "newton"])
    assert r.exit_code == 2 and "--opt-method" in r.output, r.output
