"""The optimal reference (SPEC §7): the open-loop force history minimising the paper's cost.

J = 1/2 ∫ (x - x_d)' Q (x - x_d) + f' U f dt            (Eq. 20)

on the nominal model x' = F(x, f) (Eq. 13, 22) over the scenario's horizon. Discretisation
(the NLP that is solved):

- f is piecewise constant on a *control grid* of step ``control_dt`` (a whole multiple of
  the integration step ``dt``; it may be coarser than ``dt``);
- the state is propagated by classical RK4 with step ``dt`` (f held over each step);
- the state cost is the trapezoidal rule on the RK4 nodes, the input cost is exact for
  the piecewise-constant f.

The gradient of this discrete J is obtained by reverse-mode automatic differentiation
through the RK4 rollout: that *is* the exact discrete adjoint (the costate recursion of
Eq. 23-24 for the discretised system; the Pontryagin condition dH/df = 0 of Eq. 25 is its
stationarity condition). The NLP is solved with L-BFGS (``scipy.optimize.minimize``,
method ``L-BFGS-B`` without bounds) on the jitted value-and-gradient, started from the
SMC run's force history (the paper's steepest-descent idea carried to convergence).

Coordinates. Plain open-loop shooting in f is the same NLP but very badly conditioned over a
200 s horizon (an early yaw moment swings the whole remaining path: |dJ/df| reaches 1e10-1e13 on
the lawn-mower), so L-BFGS first works in SMC-stabilised coordinates v, f_k = v_k + f_SMC(x(t_k))
(:func:`stabilised_rollout`; v = 0 is exactly the SMC history), optionally followed by a polish
in f. Both |dJ/df| and |dJ/dv| are reported; on the depth run the polish converges in f to
|dJ/df| ~ 1e-5, on the lawn-mower the stabilised coordinates are the meaningful measure.

The optimum is open loop on the *nominal* model. To compare it with SMC and SOSMC on the
same (uncertain) plant, :func:`closed_loop_tracking` runs it with SMC feedback on the
residual: f = f*(t) + f_SMC(x; x*) - f_SMC(x*; x*), i.e. the SMC of Eq. 16-19 tracking the
optimal trajectory x*(t) instead of x_d(t), with f* as feed-forward. On the nominal plant
this reproduces f* exactly (the feedback is zero along x*).
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial
from typing import Callable

import jax
import numpy as np

from ._jax import jnp
from .control.smc import smc_force
from .errors import ConfigError, DivergenceError
from .plant import nominal_derivative, plant_derivative
from .reference import RefPoint, reference_point
from .simulate import closed_loop, tracking_errors
from .vehicle import jacobian


# --------------------------------------------------------------------------- the discrete problem
def rk4(fun: Callable, x, f, h):
    """One classical RK4 step of x' = fun(x, f) with f held over the step (zero-order hold)."""
    k1 = fun(x, f)
    k2 = fun(x + 0.5 * h * k1, f)
    k3 = fun(x + 0.5 * h * k2, f)
    k4 = fun(x + h * k3, f)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(fun: Callable, x0, F, dt: float, control_every: int):
    """States at every RK4 node, shape (K * control_every + 1, nx), for the force history F (K, m)."""

    def interval(x, f):
        def sub(y, _):
            y1 = rk4(fun, y, f, dt)
            return y1, y1

        x_end, xs = jax.lax.scan(sub, x, None, length=control_every)
        return x_end, xs

    _, xs = jax.lax.scan(interval, x0, F)
    return jnp.concatenate([x0[None], xs.reshape(-1, x0.shape[0])], 0)


def discrete_cost(fun: Callable, x0, F, xd, Q, U, dt: float, control_every: int):
    """Discrete Eq. 20: trapezoidal state cost on the RK4 nodes + exact input cost of the held F."""
    xs = rollout(fun, x0, F, dt, control_every)
    return _cost(xs, F, xd, Q, U, dt, control_every)


def _cost(xs, F, xd, Q, U, dt, control_every):
    e = xs - xd
    qe = jnp.einsum("ti,ij,tj->t", e, Q, e)
    state = dt * (jnp.sum(qe) - 0.5 * (qe[0] + qe[-1]))
    inputs = dt * control_every * jnp.einsum("ki,ij,kj->", F, U, F)
    return 0.5 * (state + inputs)


def stabilised_rollout(fun: Callable, feedback: Callable, x0, V, dt: float, control_every: int):
    """Rollout with f_k = V_k + feedback(x(t_k), k) held over control interval k.

    Returns (states at the RK4 nodes, the applied open-loop force history F). The map V -> F is
    a bijection (F_k depends on V_0..V_k only, with unit diagonal), so minimising over V is
    minimising over F: the same NLP, but the adjoint now runs through a stable closed loop.
    """

    def interval(x, vk):
        v, k = vk
        f = v + feedback(x, k)

        def sub(y, _):
            y1 = rk4(fun, y, f, dt)
            return y1, y1

        x_end, xs = jax.lax.scan(sub, x, None, length=control_every)
        return x_end, (xs, f)

    _, (xs, F) = jax.lax.scan(interval, x0, (V, jnp.arange(V.shape[0])))
    return jnp.concatenate([x0[None], xs.reshape(-1, x0.shape[0])], 0), F


@dataclasses.dataclass
class SolverReport:
    """Convergence of one L-BFGS solve: J before and after, gradient norms, iterations, wall time."""

    J0: float
    J: float
    grad_norm0: float
    grad_norm: float
    iterations: int
    evaluations: int
    wall_s: float
    converged: bool
    message: str
    grad_norm_v0: float = float("nan")  # |dJ/dv| in the SMC-stabilised coordinates (start, end)
    grad_norm_v: float = float("nan")


def lbfgs(value_and_grad: Callable, z0: np.ndarray, *, rel_gtol: float = 1e-6, maxiter: int = 5000,
          history: int = 30) -> tuple[np.ndarray, SolverReport]:
    """Minimise with scipy's L-BFGS-B (no bounds) until max|g| <= rel_gtol * max|g0| (or maxiter)."""
    from scipy.optimize import minimize

    shape = z0.shape
    n_eval = {"n": 0}

    last = {}

    def fg(z):
        n_eval["n"] += 1
        v, g = value_and_grad(jnp.asarray(z.reshape(shape)))
        v, g = float(v), np.asarray(g, dtype=float).ravel()
        if not (np.isfinite(v) and np.all(np.isfinite(g))):
            # a trial step left the model's validity (e.g. theta -> 90 deg): report a huge cost so
            # the line search backtracks; the accepted iterates are always finite
            return 1e6 * abs(last.get("v", 1.0)) + 1e30, last.get("g", np.zeros_like(z))
        if not last or v < last["v"]:
            last.update(v=v, g=g)
        return v, g

    J0, g0 = fg(z0.ravel())
    gtol = rel_gtol * float(np.max(np.abs(g0)))
    t0 = time.perf_counter()
    res = minimize(fg, z0.ravel(), jac=True, method="L-BFGS-B",
                   options=dict(maxiter=maxiter, maxfun=4 * maxiter, maxcor=history, gtol=gtol, ftol=1e-15))
    wall = time.perf_counter() - t0
    J, g = fg(res.x)
    conv = bool(np.max(np.abs(g)) <= gtol * 1.0000001) or bool(res.success)
    return res.x.reshape(shape), SolverReport(J0, J, float(np.linalg.norm(g0)), float(np.linalg.norm(g)),
                                              int(res.nit), n_eval["n"], wall, conv, str(res.message))


# --------------------------------------------------------------------------- the scenario's optimum
@dataclasses.dataclass
class OptimalResult:
    """The converged optimum of one scenario (arrays in SI units, on the free DOFs).

    ``t`` RK4 nodes (s); ``x`` nominal optimal trajectory at the nodes; ``xd`` the reference;
    ``F`` (K, m) the optimal force history on the control grid; ``F_smc`` the SMC history it
    started from; ``report`` the solver's convergence; ``J_smc_closed_loop`` the discrete J of
    the SMC closed loop on the nominal plant at ``dt`` (no control-grid averaging).
    """

    scenario: str
    q_scale: float
    u_scale: float
    dt: float
    control_dt: float
    t: np.ndarray
    x: np.ndarray
    xd: np.ndarray
    F: np.ndarray
    F_smc: np.ndarray
    report: SolverReport
    J_smc_closed_loop: float
    nominal_metrics: dict
    closed_loop_metrics: dict | None = None

    @property
    def J(self) -> float:
        return self.report.J

    @property
    def J_smc(self) -> float:
        return self.report.J0


def _problem(scn, dt: float, control_dt: float, q_scale: float, u_scale: float, Q=None, U=None):
    from .scenario import check_multiple

    if not dt > 0 or not control_dt > 0:
        raise ConfigError(f"dt and control_dt must be > 0 (got {dt:g}, {control_dt:g})")
    if not q_scale > 0 or not u_scale > 0:
        raise ConfigError(f"--q and --u must be > 0 (got {q_scale:g}, {u_scale:g})")
    check_multiple(control_dt, dt, "control_dt")
    check_multiple(scn.t_final, control_dt, "t_final")
    ctrl = scn.controller("smc")
    Q = ctrl.Q if Q is None else jnp.asarray(Q)
    U = ctrl.U if U is None else jnp.asarray(U)
    every = int(round(control_dt / dt))
    K = int(round(scn.t_final / control_dt))
    veh, ref = scn.vehicle, scn.reference
    t = np.arange(K * every + 1) * dt
    xd = jax.vmap(lambda tt: reference_point(veh, ref, tt).x)(jnp.asarray(t))
    return ctrl, q_scale * Q, u_scale * U, every, K, t, xd


def smc_history(scn, dt: float, control_dt: float, uncertainty: str = "none"):
    """The SMC closed loop's forces at every RK4 step (n_steps, m) and its states (n_steps + 1, nx)."""
    ctrl = scn.controller("smc")
    n_steps = int(round(scn.t_final / dt))
    out = closed_loop(scn.vehicle, scn.plant_uncertainty(uncertainty), scn.reference, ctrl, scn.initial_state(),
                      dt=dt, n_steps=n_steps, record=True)
    if bool(out.failed):
        raise DivergenceError(f"the SMC run of '{scn.name}' diverged at dt = {dt:g} s; try a smaller --dt")
    return np.asarray(out.records["f"][:-1]), np.asarray(out.records["x"])


def path_metrics(veh, x, xd_eta, t) -> dict:
    """Path / yaw errors of a trajectory sampled at nodes ``t`` (trapezoidal averages; RMS included)."""
    n = veh.n_free
    rp = RefPoint(eta=xd_eta, eta_dot=xd_eta, nu=xd_eta, nu_dot=xd_eta)
    ep, ey, ex = jax.vmap(lambda xx, r: tracking_errors(veh, xx, r))(jnp.asarray(x), rp)
    ep, ey, ex = (np.asarray(a) for a in (ep, ey, ex))
    T = t[-1] - t[0]
    trap = lambda y: float(np.trapezoid(y, t) / T)  # noqa: E731
    del n
    return dict(
        path_error_rms_mm=1e3 * np.sqrt(trap(ep**2)), path_error_avg_mm=1e3 * trap(ep),
        path_error_max_mm=1e3 * float(ep.max()), yaw_error_avg_deg=float(np.degrees(trap(ey))),
        yaw_error_max_deg=float(np.degrees(ey.max())), x_error_avg_mm=1e3 * trap(ex),
    )


def optimal(scn, *, q_scale: float = 1.0, u_scale: float = 1.0, Q=None, U=None, dt: float = 0.1,
            control_dt: float = 0.1, rel_gtol: float = 1e-6, maxiter: int = 2000, polish_iter: int = 0, F_init=None,
            closed_loop_check: bool = True) -> OptimalResult:
    """Solve SPEC §7 for a scenario: min over piecewise-constant f of the discrete Eq. 20 (Q, U scaled by
    ``q_scale``, ``u_scale``), nominal model, RK4 at ``dt``, f on a ``control_dt`` grid, from the SMC history.

    Variables: f_k = v_k + f_SMC(x(t_k), x_d(t_k)) (Eq. 16-19 as a fixed feedback, see
    :func:`stabilised_rollout`); v = 0 *is* the SMC run's force history (SMC sampled every ``control_dt``
    on the nominal plant), so J at v = 0 is J_SMC. A plain open-loop shooting in f is the same NLP
    but so badly conditioned over a 200 s horizon (an early yaw moment swings the whole path) that
    L-BFGS stalls; the feedback only changes the coordinates. ``F_init`` (K, m) warm-starts from another force history (frontiers).
    ``polish_iter`` > 0 spends the last iterations in the plain f coordinates. With ``closed_loop_check``
    the optimum is also run on the scenario's plant (:func:`closed_loop_tracking`).
    """
    ctrl, Qs, Us, every, K, t, xd = _problem(scn, dt, control_dt, q_scale, u_scale, Q, U)
    veh, ref = scn.vehicle, scn.reference
    x0 = scn.initial_state()
    fun = lambda x, f: nominal_derivative(veh, x, f)  # noqa: E731
    rps = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(K) * control_dt)
    feedback = lambda x, k: smc_force(veh, ctrl, x, jax.tree_util.tree_map(lambda a: a[k], rps)).f  # noqa: E731

    def cost_v(V):
        xs, F = stabilised_rollout(fun, feedback, x0, V, dt, every)
        return _cost(xs, F, xd, Qs, Us, dt, every)

    # J of the SMC closed loop with f updated at every RK4 step (no control-grid hold), same functional
    f_steps, _ = smc_history(scn, dt, control_dt)
    J_cl = float(discrete_cost(fun, x0, jnp.asarray(f_steps), xd, Qs, Us, dt, 1))
    m = veh.B.shape[1]
    # precondition: z = sqrt(control_dt) v makes the input part of the Hessian ~ U
    s = np.sqrt(dt * every)
    vg = jax.jit(jax.value_and_grad(lambda z: cost_v(z / s)))
    if F_init is None:
        start = np.zeros((K, m))
    else:  # the v that reproduces the open-loop history F_init
        F_init = jnp.asarray(F_init)
        if F_init.shape != (K, m):
            raise ConfigError(f"F_init must have shape {(K, m)} (got {F_init.shape})")
        xs0 = rollout(fun, x0, F_init, dt, every)[::every][:K]
        start = np.asarray(F_init - jax.vmap(feedback)(xs0, jnp.arange(K)))
    vg(jnp.asarray(start * s))  # compile outside the timed solve
    n_stab = maxiter if polish_iter <= 0 else max(1, maxiter - polish_iter)
    z, rep = lbfgs(vg, start * s, rel_gtol=rel_gtol, maxiter=n_stab)
    V = z / s
    gv0, gv = rep.grad_norm0 * s, rep.grad_norm * s  # |dJ/dv| in N-based units
    J_smc = float(cost_v(jnp.zeros((K, m))))
    _, F_smc = stabilised_rollout(fun, feedback, x0, jnp.zeros((K, m)), dt, every)
    _, F = stabilised_rollout(fun, feedback, x0, jnp.asarray(V), dt, every)
    # polish in the plain open-loop coordinates f (cheaper per evaluation, well conditioned near the
    # optimum); the gradient norm reported is always that of dJ/df, the NLP's own variables
    cost_f = partial(discrete_cost, fun, x0, xd=xd, Q=Qs, U=Us, dt=dt, control_every=every)
    vgf = jax.jit(jax.value_and_grad(lambda z: cost_f(z / s)))
    zf0 = np.asarray(F) * s
    if polish_iter > 0:
        vgf(jnp.asarray(zf0))
        zf, rep2 = lbfgs(vgf, zf0, rel_gtol=rel_gtol, maxiter=polish_iter)
        if rep2.J <= rep.J:
            F = zf / s
            rep = SolverReport(J_smc, rep2.J, 0.0, rep2.grad_norm, rep.iterations + rep2.iterations,
                               rep.evaluations + rep2.evaluations, rep.wall_s + rep2.wall_s, rep2.converged,
                               f"stabilised: {rep.message}; open-loop polish: {rep2.message}")
    g0 = np.asarray(vgf(jnp.asarray(np.asarray(F_smc) * s))[1]) * s
    gF = np.asarray(vgf(jnp.asarray(np.asarray(F) * s))[1]) * s
    rep.J0 = J_smc
    rep.J = float(cost_f(jnp.asarray(F)))
    rep.grad_norm0 = float(np.linalg.norm(g0))  # |dJ/df| at the SMC history
    rep.grad_norm = float(np.linalg.norm(gF))   # |dJ/df| at the optimum
    rep.grad_norm_v0, rep.grad_norm_v = float(gv0), float(gv)
    xs = rollout(fun, x0, jnp.asarray(F), dt, every)
    F, F_smc, xs = np.asarray(F), np.asarray(F_smc), np.asarray(xs)
    # the optimum is an open-loop history: replaying F without feedback gives the same trajectory
    n = veh.n_free
    nom = path_metrics(veh, xs, xd[:, n:], t)
    nom["effort"] = float(dt * every * np.sum(F**2))
    nom["J"] = rep.J
    res = OptimalResult(scn.name, q_scale, u_scale, dt, control_dt, t, xs, np.asarray(xd), F, F_smc, rep, J_cl, nom)
    if closed_loop_check:
        res.closed_loop_metrics = closed_loop_tracking(scn, res)
    return res


def closed_loop_tracking(scn, res: OptimalResult, uncertainty: str | None = None, seed: int | None = None) -> dict:
    """Run the optimum on the scenario's (uncertain) plant: f = f* + f_SMC(x; x*) - f_SMC(x*; x*).

    The SMC (Eq. 16-19, the scenario's gains) tracks the optimal trajectory x*(t): its reference point
    is eta* , nu*, eta*' = J(eta*) nu*, nu*' = F_nu(x*, f*). RK4 at the optimum's ``dt``, f held per step.
    Returns the §8 metrics (and RMS path error) against the scenario's reference x_d.
    """
    veh = scn.vehicle
    n = veh.n_free
    ctrl = scn.controller("smc")
    unc = scn.plant_uncertainty(uncertainty, seed)
    every = int(round(res.control_dt / res.dt))
    f_steps = jnp.repeat(jnp.asarray(res.F), every, axis=0)
    xs = jnp.asarray(res.x)
    h = res.dt

    def refpoint(xk, fk):
        nu_s, eta_s = xk[:n], xk[n:]
        eta_dot = veh.reduce(jacobian(veh.expand(eta_s)) @ veh.expand(nu_s))
        nu_dot = nominal_derivative(veh, xk, fk)[:n]
        return RefPoint(eta=eta_s, eta_dot=eta_dot, nu=nu_s, nu_dot=nu_dot)

    def step(carry, k):
        x, fail = carry
        rp = refpoint(xs[k], f_steps[k])
        f = f_steps[k] + smc_force(veh, ctrl, x, rp).f - smc_force(veh, ctrl, xs[k], rp).f
        t = k * h
        k1 = plant_derivative(veh, unc, t, x, f)
        k2 = plant_derivative(veh, unc, t + 0.5 * h, x + 0.5 * h * k1, f)
        k3 = plant_derivative(veh, unc, t + 0.5 * h, x + 0.5 * h * k2, f)
        k4 = plant_derivative(veh, unc, t + h, x + h * k3, f)
        x1 = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        fail = fail | ~jnp.all(jnp.isfinite(x1))
        return (jnp.where(fail, x, x1), fail), (x, f)

    run = jax.jit(lambda: jax.lax.scan(step, (xs[0], jnp.asarray(False)), jnp.arange(f_steps.shape[0])))
    (x_end, failed), (xr, fr) = run()
    if bool(failed):
        raise DivergenceError(f"the optimum tracked by SMC diverged on the '{scn.uncertainty}' plant")
    xr = np.concatenate([np.asarray(xr), np.asarray(x_end)[None]], 0)
    fr = np.asarray(fr)
    out = path_metrics(veh, xr, res.xd[:, n:], res.t)
    out["effort"] = float(h * np.sum(fr**2))
    return out


# --------------------------------------------------------------------------- output
def result_dataset(res: OptimalResult, scn):
    """The optimum as an xarray Dataset (nominal trajectory, reference, force history, convergence attrs)."""
    import xarray as xr

    veh = scn.vehicle
    n = veh.n_free
    from .vehicle import ETA_NAMES, NU_NAMES

    names = [NU_NAMES[i] for i in veh.free] + [ETA_NAMES[i] for i in veh.free]
    tc = np.arange(res.F.shape[0]) * res.control_dt
    rep = res.report
    attrs = dict(
        scenario=res.scenario, q_scale=res.q_scale, u_scale=res.u_scale, dt=res.dt, control_dt=res.control_dt,
        J=rep.J, J_smc_history=rep.J0, J_smc_closed_loop=res.J_smc_closed_loop, grad_norm=rep.grad_norm,
        grad_norm0=rep.grad_norm0, iterations=rep.iterations, evaluations=rep.evaluations, wall_s=rep.wall_s,
        converged=int(rep.converged), solver_message=rep.message, model="nominal (SPEC §2), RK4, f held per control step",
        **{f"nominal_{k}": v for k, v in res.nominal_metrics.items()},
        **({f"closed_loop_{k}": v for k, v in (res.closed_loop_metrics or {}).items()}),
    )
    ds = xr.Dataset(
        dict(
            x=(("time", "state"), res.x), x_d=(("time", "state"), res.xd),
            f=(("control_time", "input"), res.F, dict(units="N or N m", long_name="optimal force history")),
            f_smc=(("control_time", "input"), res.F_smc, dict(long_name="SMC force history (start)")),
        ),
        coords=dict(time=("time", res.t, dict(units="s")), control_time=("control_time", tc, dict(units="s")),
                    state=names, input=list(veh.inputs)),
        attrs=attrs,
    )
    del n
    return ds
