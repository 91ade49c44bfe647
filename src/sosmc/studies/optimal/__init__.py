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
stationarity condition). Its norm |dJ/df| at the returned history is the convergence
certificate, whatever solver produced it.

Solvers, both started from the SMC run's force history (the paper's steepest-descent idea
carried to convergence):

- ``ddp`` (default, :class:`DDP`): differential dynamic programming — the stage-wise Newton
  method of optimal control. Backward Riccati pass (``lax.scan``) on step Jacobians from
  ``jax.jacfwd`` plus the second-order dynamics term, forward pass of the resulting local
  feedback policy, line search on the true discrete J, Gauss-Newton (iLQR) fallback and
  Levenberg regularisation where the second-order Q_uu is not positive definite. It
  converges quadratically: the 200 s lawn-mower in about 20 iterations to a Newton decrement
  at the rounding level of J.
- ``lbfgs``: L-BFGS (``scipy.optimize.minimize``, ``L-BFGS-B`` without bounds) on the jitted
  value-and-gradient. Plain open-loop shooting in f is very badly conditioned over a 200 s
  horizon (an early yaw moment swings the whole remaining path: |dJ/df| reaches 1e10-1e13 on
  the lawn-mower), so it first works in SMC-stabilised coordinates v, f_k = v_k + f_SMC(x(t_k))
  (:func:`stabilised_rollout`; v = 0 is exactly the SMC history), optionally followed by a
  polish in f. It converges on the depth run but not on the lawn-mower (thousands of
  iterations leave |dJ/df| ~ 1e4); it is kept for comparison and as an independent check.

The optimum is open loop on the *nominal* model. To compare it with SMC and SOSMC on the
same (uncertain) plant, :func:`closed_loop_tracking` runs it with SMC feedback on the
residual: f = f*(t) + f_SMC(x; x*) - f_SMC(x*; x*), i.e. the SMC of Eq. 16-19 tracking the
optimal trajectory x*(t) instead of x_d(t), with f* as feed-forward. On the nominal plant
this reproduces f* exactly (the feedback is zero along x*).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from functools import partial
from typing import Callable

import jax
import numpy as np

from ...model import _components as C
from ...sim import integrators as integrate
from ..._jax import jnp
from ...control.smc import smc_force
from ...errors import ConfigError, DivergenceError
from ...model.plant import nominal_derivative, plant_derivative
from ...model.reference import RefPoint, reference_point
from ...sim.loop import closed_loop
from ...sim.metrics import tracking_errors


# --------------------------------------------------------------------------- the discrete problem
def rk4(fun: Callable, x, f, h):
    """One classical RK4 step of x' = fun(x, f) with f held over the step (zero-order hold)."""
    z = jnp.zeros(())
    return integrate.rk4(lambda y, _: fun(y, f), x, h, (z, z, z))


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
    grad_norm_v0: float = float("nan")  # |dJ/dv| in the SMC-stabilised coordinates (at the SMC history, end)
    grad_norm_v: float = float("nan")
    decrement: float = float("nan")     # DDP: Newton decrement at the returned point
    method: str = "lbfgs"
    compile_s: float = 0.0              # DDP: compiling its pieces, before (and not in) wall_s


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


# --------------------------------------------------------------------------- DDP (the default solver)
@functools.lru_cache(maxsize=32)
def _ddp_kernels(fun: Callable, dt: float, every: int) -> dict:
    """The jitted pieces of :class:`DDP` for a model ``fun(p, x, f)`` (p: a pytree of parameters, passed at
    call time). Cached on (fun, dt, every), so every solver on the same model function — each scenario,
    Q and U of a frontier, each test — shares one compilation per array shape."""

    def step(p, x, f):
        fp = partial(fun, p)
        if every == 1:
            return rk4(fp, x, f, dt)
        return jax.lax.fori_loop(0, every, lambda _, y: rk4(fp, y, f, dt), x)

    def nodes(p, x, f):  # the RK4 nodes inside the interval, x itself first
        if every == 1:
            return x[None]

        def sub(y, _):
            y1 = rk4(partial(fun, p), y, f, dt)
            return y1, y1

        _, ys = jax.lax.scan(sub, x, None, length=every - 1)
        return jnp.concatenate([x[None], ys], 0)

    def stage(p, x, f, xdk, wk, Q, U):
        e = nodes(p, x, f) - xdk
        return 0.5 * (jnp.sum(wk * jnp.einsum("ti,ij,tj->t", e, Q, e)) + dt * every * (f @ U @ f))

    def terminal(x, xdN, wN, Q):
        e = x - xdN
        return 0.5 * wN * (e @ Q @ e)

    def derivatives(p, xs, F, xd_s, w_s, xdN, wN, Q, U):
        """Step Jacobians and stage-cost derivatives along (xs, F), vmapped over k."""
        A, B = jax.vmap(jax.jacfwd(partial(step, p), argnums=(0, 1)))(xs[:-1], F)
        ax = (0, 0, 0, 0, None, None)
        lx, lu = jax.vmap(jax.grad(partial(stage, p), argnums=(0, 1)), ax)(xs[:-1], F, xd_s, w_s, Q, U)
        H = jax.vmap(jax.hessian(partial(stage, p), argnums=(0, 1)), ax)(xs[:-1], F, xd_s, w_s, Q, U)
        Vx = jax.grad(terminal)(xs[-1], xdN, wN, Q)
        Vxx = jax.hessian(terminal)(xs[-1], xdN, wN, Q)
        return A, B, lx, lu, H[0][0], H[1][1], H[1][0], Vx, Vxx

    def backward(p, xs, F, derivs, mu, second_order):
        A, B, lx, lu, lxx, luu, lux, Vx, Vxx = derivs
        m = F.shape[1]

        def body(carry, inp):
            Vx, Vxx, ok = carry
            A, B, lx, lu, lxx, luu, lux, x, f = inp
            Qx, Qu = lx + A.T @ Vx, lu + B.T @ Vx
            Qxx, Quu, Qux = lxx + A.T @ Vxx @ A, luu + B.T @ Vxx @ B, lux + B.T @ Vxx @ A
            if second_order:  # + d2/dz2 (V_x' step(z)), the term iLQR drops
                Hd = jax.hessian(lambda x, f: Vx @ step(p, x, f), argnums=(0, 1))(x, f)
                Qxx, Quu, Qux = Qxx + Hd[0][0], Quu + Hd[1][1], Qux + Hd[1][0]
            L = jnp.linalg.cholesky(0.5 * (Quu + Quu.T) + mu * jnp.eye(m))
            ok = ok & jnp.all(jnp.isfinite(L))
            kk = -jax.scipy.linalg.cho_solve((L, True), Qu)
            KK = -jax.scipy.linalg.cho_solve((L, True), Qux)
            Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
            Vxx = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
            return (Vx, 0.5 * (Vxx + Vxx.T), ok), (kk, KK, kk @ Qu, 0.5 * kk @ Quu @ kk)

        (_, _, ok), (kk, KK, d1, d2) = jax.lax.scan(
            body, (Vx, Vxx, jnp.asarray(True)), (A, B, lx, lu, lxx, luu, lux, xs[:-1], F), reverse=True)
        d1, d2 = jnp.sum(d1), jnp.sum(d2)
        return kk, KK, d1, d2, ok & jnp.isfinite(d1) & jnp.isfinite(d2)

    def forward(p, x0, xs, F, kk, KK, alpha):
        def body(x, inp):
            xb, fb, k, Kg = inp
            f = fb + alpha * k + Kg @ (x - xb)
            return step(p, x, f), f

        _, Fn = jax.lax.scan(body, x0, (xs[:-1], F, kk, KK))
        return Fn

    def cost(p, x0, F, xd, Q, U):
        return discrete_cost(partial(fun, p), x0, F, xd, Q, U, dt, every)

    return dict(cost=jax.jit(cost), grad=jax.jit(jax.grad(cost, argnums=2)),
                nodes=jax.jit(lambda p, x0, F: rollout(partial(fun, p), x0, F, dt, every)[::every]),
                trajectory=jax.jit(lambda p, x0, F: rollout(partial(fun, p), x0, F, dt, every)),
                derivatives=jax.jit(derivatives), backward=jax.jit(backward, static_argnames="second_order"),
                forward=jax.jit(forward))


class DDP:
    """Differential dynamic programming on the discrete NLP of this module (same J, same rollout).

    Stage k maps (x_k, f_k) to x_{k+1} by ``control_every`` RK4 steps with f_k held; its cost is the
    trapezoidal state cost of the RK4 nodes inside the interval plus the exact input cost, so the
    stage costs and the terminal cost add up to :func:`discrete_cost` exactly.

    One iteration: linearise the stages along the current trajectory (step Jacobians by ``jax.jacfwd``,
    vmapped over k), a backward Riccati pass (``lax.scan``) for the local policy
    f_k = f̄_k + α k_k + K_k (x_k - x̄_k), and a forward pass of that policy with a backtracking line
    search on the true discrete J of the resulting open-loop history. The backward pass is full
    second-order DDP (the Hessian of V_x' x_{k+1}(x, f), Hessian-vector products of the RK4 step, is
    added to Q_xx, Q_uu, Q_ux), which converges quadratically near the optimum; where that Q_uu is
    not positive definite (far from the optimum) the iteration falls back to the Gauss-Newton
    (iLQR) pass, whose Q_uu always is, with Levenberg regularisation mu I on Q_uu grown on failure.
    The feedback K_k is what makes a 200 s horizon tractable: the forward pass is a stabilised
    rollout, so an early yaw moment no longer swings the rest of the path unchecked.

    The jitted pieces (:func:`_ddp_kernels`) take x0, x_d, Q, U and the model's parameters as
    arguments, so the frontier's Q/U sweep, and every scenario with the same vehicle shapes and
    horizon, reuse one compilation.
    """

    ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.003, 0.001)

    def __init__(self, fun: Callable, dt: float, control_every: int, params=None):
        """``fun(x, f)`` the model; or, with ``params``, ``fun(params, x, f)`` with a pytree ``params`` (then
        the compiled pieces are shared by every DDP on the same ``fun``, see :func:`_ddp_kernels`)."""
        self.dt, self.every = float(dt), int(control_every)
        if params is None:
            model, params = (lambda _, x, f: fun(x, f)), ()
        else:
            model = fun
        kern = _ddp_kernels(model, self.dt, self.every)
        for name, f in kern.items():
            setattr(self, name, partial(f, params))

    def solve(self, x0, F0, xd, Q, U, *, maxiter: int = 200, tol: float = 1e-13,
              progress: Callable[[str], None] | None = None) -> tuple[np.ndarray, SolverReport]:
        """DDP from the open-loop history F0 (K, m) until the Newton decrement <= tol |J| (or maxiter).

        The Newton decrement is -sum_k k_k' Q_u,k of the full second-order step, the decrease the
        local quadratic model predicts for alpha = 1 (times two); it is the stopping test. The
        convergence certificate reported beside it is |dJ/df| by reverse-mode AD (the exact discrete
        adjoint, independent of the Riccati pass), at the start and at the end.
        """
        dt, every = self.dt, self.every
        x0, xd, Q, U = (jnp.asarray(a) for a in (x0, xd, Q, U))
        F = jnp.asarray(F0)
        K, nx = F.shape[0], xd.shape[1]
        if xd.shape[0] != K * every + 1:
            raise ConfigError(f"x_d must hold K * control_every + 1 = {K * every + 1} nodes (got {xd.shape[0]})")
        w = np.full(K * every + 1, dt)
        w[0] = w[-1] = 0.5 * dt
        xd_s, w_s = xd[:-1].reshape(K, every, nx), jnp.asarray(w[:-1].reshape(K, every))
        args = (xd_s, w_s, xd[-1], float(w[-1]), Q, U)
        tc = time.perf_counter()
        xs = self.nodes(x0, F)
        derivs = self.derivatives(xs, F, *args)
        for second_order in (True, False):  # compile every piece once, outside the timed solve
            kk, KK, *_ = self.backward(xs, F, derivs, 0.0, second_order=second_order)
        self.cost(x0, self.forward(x0, xs, F, kk, KK, 1.0), xd, Q, U).block_until_ready()
        self.grad(x0, F, xd, Q, U).block_until_ready()
        compile_s = time.perf_counter() - tc
        t0 = time.perf_counter()
        J0 = float(self.cost(x0, F, xd, Q, U))
        g0 = float(jnp.linalg.norm(self.grad(x0, F, xd, Q, U)))
        if not np.isfinite(J0):
            raise DivergenceError("the start force history leaves the model's validity (J is not finite)")
        J = J0
        mu, mu_min = 0.0, 1e-6
        n_eval, n_ddp, n_gn, it = 1, 0, 0, 0
        converged, message, decrement = False, f"stopped after {maxiter} iterations", float("nan")
        say = progress or (lambda msg: None)
        while it < maxiter:
            it += 1
            accepted = False
            derivs = self.derivatives(xs, F, *args)
            for second_order in (True, False):
                kk, KK, d1, d2, ok = self.backward(xs, F, derivs, mu if second_order else 0.0,
                                                   second_order=second_order)
                if not bool(ok):
                    continue
                d1, d2 = float(d1), float(d2)
                if second_order:
                    decrement = -d1
                    if decrement <= tol * max(1.0, abs(J)):
                        converged, message = True, f"Newton decrement {decrement:.3g} <= {tol:g} |J|"
                        break
                for alpha in self.ALPHAS:
                    Fn = self.forward(x0, xs, F, kk, KK, alpha)
                    Jn = float(self.cost(x0, Fn, xd, Q, U))
                    n_eval += 1
                    expected = -(alpha * d1 + alpha**2 * d2)
                    if np.isfinite(Jn) and J - Jn > 1e-4 * max(expected, 0.0) and Jn < J:
                        accepted = True
                        break
                if accepted:
                    n_ddp += second_order
                    n_gn += not second_order
                    break
            if converged:
                it -= 1  # the last pass only certified the point
                break
            if accepted:
                F, J = Fn, Jn
                xs = self.nodes(x0, F)
                mu = 0.0 if mu <= mu_min else mu / 10.0
                say(f"DDP iteration {it}: J = {J:.10g}, decrement {decrement:.3g}")
            else:
                mu = max(mu_min, 10.0 * mu)
                if mu > 1e10:
                    message = "no descent step found (the decrement is at the rounding level of J)"
                    break
        gF = float(jnp.linalg.norm(self.grad(x0, F, xd, Q, U)))
        wall = time.perf_counter() - t0
        msg = f"DDP: {message}; {n_ddp} second-order and {n_gn} Gauss-Newton steps"
        rep = SolverReport(J0, J, g0, gF, it, n_eval, wall, converged, msg, decrement=decrement, method="ddp",
                           compile_s=compile_s)
        return np.asarray(F), rep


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
    from ...sim.loop import check_multiple

    if not dt > 0 or not control_dt > 0:
        raise ConfigError(f"dt and control_dt must be > 0 (got {dt:g}, {control_dt:g})")
    if not q_scale > 0 or not u_scale > 0:
        raise ConfigError(f"--q and --u must be > 0 (got {q_scale:g}, {u_scale:g})")
    check_multiple(control_dt, dt, "control_dt")
    check_multiple(scn.t_final, control_dt, "t_final")
    ctrl = scn.controller("smc")
    Q0, U0 = scn.cost_weights()
    Q = Q0 if Q is None else jnp.asarray(Q)
    U = U0 if U is None else jnp.asarray(U)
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


METHODS = ("ddp", "lbfgs")
DEFAULT_MAXITER = {"ddp": 200, "lbfgs": 2000}


def ddp_solver(scn, dt: float = 0.1, control_dt: float = 0.1) -> DDP:
    """A :class:`DDP` on the scenario's nominal model; reusable across Q, U and start histories."""
    every = int(round(control_dt / dt))
    return DDP(nominal_derivative, dt, every, params=scn.vehicle)


def optimal(scn, *, q_scale: float = 1.0, u_scale: float = 1.0, Q=None, U=None, dt: float = 0.1,
            control_dt: float = 0.1, method: str = "ddp", maxiter: int | None = None, tol: float = 1e-13,
            rel_gtol: float = 1e-6, polish_iter: int = 0, F_init=None, closed_loop_check: bool = True,
            solver: DDP | None = None, progress: Callable[[str], None] | None = None) -> OptimalResult:
    """Solve SPEC §7 for a scenario: min over piecewise-constant f of the discrete Eq. 20 (Q, U scaled by
    ``q_scale``, ``u_scale``), nominal model, RK4 at ``dt``, f on a ``control_dt`` grid, from the SMC history.

    The start is the SMC run's force history (SMC of Eq. 16-19 sampled every ``control_dt`` on the
    nominal plant), or ``F_init`` (K, m), another open-loop history (the frontier's homotopy).

    ``method="ddp"`` (default): :class:`DDP` until the Newton decrement is <= ``tol`` |J| (at most
    ``maxiter`` iterations, default 200); ``solver`` reuses a compiled :func:`ddp_solver`.
    ``method="lbfgs"``: L-BFGS in SMC-stabilised coordinates f_k = v_k + f_SMC(x(t_k), x_d(t_k))
    (:func:`stabilised_rollout`; v = 0 *is* the SMC history) until max|g| <= ``rel_gtol`` max|g0|,
    with ``polish_iter`` of its ``maxiter`` (default 2000) iterations spent in the plain f coordinates.
    It is kept for comparison: on the 200 s lawn-mower it does not converge in thousands of
    iterations (the problem is too badly conditioned), where DDP converges in tens.

    Either way J is the discrete J of the returned open-loop history and ``report.grad_norm`` is
    |dJ/df| by the exact discrete adjoint. With ``closed_loop_check`` the optimum is also run on the
    scenario's plant (:func:`closed_loop_tracking`).
    """
    if method not in METHODS:
        raise ConfigError(f"unknown method '{method}'; choose from {', '.join(METHODS)}")
    maxiter = DEFAULT_MAXITER[method] if maxiter is None else int(maxiter)
    if maxiter < 1 or polish_iter < 0:
        raise ConfigError(f"maxiter must be >= 1 and polish_iter >= 0 (got {maxiter}, {polish_iter})")
    if method == "ddp" and polish_iter:
        raise ConfigError("polish_iter (the open-loop L-BFGS polish) applies to method 'lbfgs' only")
    ctrl, Qs, Us, every, K, t, xd = _problem(scn, dt, control_dt, q_scale, u_scale, Q, U)
    veh, ref = scn.vehicle, scn.reference
    x0 = scn.initial_state()
    fun = lambda x, f: nominal_derivative(veh, x, f)  # noqa: E731
    rps = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(K) * control_dt)
    feedback = _smc_feedback(veh, ctrl, rps)
    m = veh.B.shape[1]
    # J of the SMC closed loop with f updated at every RK4 step (no control-grid hold), same functional
    f_steps, _ = smc_history(scn, dt, control_dt)
    J_cl = float(_ddp_kernels(nominal_derivative, float(dt), 1)["cost"](veh, x0, jnp.asarray(f_steps), xd, Qs, Us))
    F_smc = _smc_start(veh, ctrl, rps, x0, dt, every)
    if F_init is not None:
        F_init = jnp.asarray(F_init)
        if F_init.shape != (K, m):
            raise ConfigError(f"F_init must have shape {(K, m)} (got {F_init.shape})")
    if method == "ddp":
        if solver is None:
            solver = ddp_solver(scn, dt, control_dt)
        elif (solver.dt, solver.every) != (float(dt), every):
            raise ConfigError(f"the DDP solver was built for dt = {solver.dt:g}, control_every = {solver.every}")
        F, rep = solver.solve(x0, F_smc if F_init is None else F_init, xd, Qs, Us, maxiter=maxiter, tol=tol,
                              progress=progress)
        J_smc = float(solver.cost(x0, F_smc, xd, Qs, Us))
        g_smc = float(jnp.linalg.norm(solver.grad(x0, F_smc, xd, Qs, Us)))
        cost_f = lambda F: solver.cost(x0, F, xd, Qs, Us)  # noqa: E731
    else:
        F, rep = _solve_lbfgs(fun, feedback, x0, xd, Qs, Us, dt, every, K, m, F_init, rel_gtol, maxiter,
                              polish_iter)
        cost_f = jax.jit(partial(discrete_cost, fun, x0, xd=xd, Q=Qs, U=Us, dt=dt, control_every=every))
        gradf = jax.jit(jax.grad(cost_f))
        J_smc = float(cost_f(F_smc))
        g_smc = float(jnp.linalg.norm(gradf(F_smc)))
        rep.grad_norm = float(jnp.linalg.norm(gradf(jnp.asarray(F))))  # |dJ/df| at the optimum
    rep.J0 = J_smc                  # J and |dJ/df| at the SMC history, whatever the start was
    rep.grad_norm0 = g_smc
    # the same exact adjoint through the SMC-stabilised rollout, v = F - f_SMC(x(t_k)) along F's trajectory. In f
    # the problem is so stiff along the first steps (open loop, the sway/yaw motion drifts away over 200 s; on the
    # lawn-mower at Q x 1e3 the curvature of J along dJ/df at the optimum measures ~1e23) that |dJ/df| keeps a
    # floor set by the rounding of f (~1e-14 relative); in v the same stationarity is well conditioned
    V = _stabilised_coordinates(veh, ctrl, rps, x0, jnp.asarray(F), dt, every)
    rep.grad_norm_v0 = float(jnp.linalg.norm(_stabilised_grad(veh, ctrl, rps, x0, jnp.zeros_like(V), xd, Qs, Us,
                                                              dt, every)))
    rep.grad_norm_v = float(jnp.linalg.norm(_stabilised_grad(veh, ctrl, rps, x0, V, xd, Qs, Us, dt, every)))
    rep.J = float(cost_f(jnp.asarray(F)))
    xs = _ddp_kernels(nominal_derivative, float(dt), every)["trajectory"](veh, x0, jnp.asarray(F))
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


def _smc_feedback(veh, ctrl, rps):
    return lambda x, k: smc_force(veh, ctrl, x, jax.tree_util.tree_map(lambda a: a[k], rps)).f


@partial(jax.jit, static_argnums=(4, 5))
def _smc_start(veh, ctrl, rps, x0, dt, every):
    """The SMC history on the control grid: the stabilised rollout with v = 0 on the nominal model."""
    V = jnp.zeros((rps.eta.shape[0], veh.B.shape[1]))
    return stabilised_rollout(lambda x, f: nominal_derivative(veh, x, f), _smc_feedback(veh, ctrl, rps), x0, V,
                              dt, every)[1]


@partial(jax.jit, static_argnums=(5, 6))
def _stabilised_coordinates(veh, ctrl, rps, x0, F, dt, every):
    """v_k = F_k - f_SMC(x(t_k)) along the open-loop trajectory of F (the inverse of :func:`stabilised_rollout`)."""
    xs = rollout(lambda x, f: nominal_derivative(veh, x, f), x0, F, dt, every)[::every][:-1]
    return F - jax.vmap(_smc_feedback(veh, ctrl, rps))(xs, jnp.arange(F.shape[0]))


@partial(jax.jit, static_argnums=(8, 9))
def _stabilised_grad(veh, ctrl, rps, x0, V, xd, Q, U, dt, every):
    """dJ/dv in the SMC-stabilised coordinates (reverse-mode AD through :func:`stabilised_rollout`)."""

    def cost_v(V):
        xs, F = stabilised_rollout(lambda x, f: nominal_derivative(veh, x, f), _smc_feedback(veh, ctrl, rps), x0, V,
                                   dt, every)
        return _cost(xs, F, xd, Q, U, dt, every)

    return jax.grad(cost_v)(V)


def _solve_lbfgs(fun, feedback, x0, xd, Qs, Us, dt, every, K, m, F_init, rel_gtol, maxiter, polish_iter):
    """L-BFGS in the SMC-stabilised coordinates v, then optionally in f (``method="lbfgs"``)."""

    def cost_v(V):
        xs, F = stabilised_rollout(fun, feedback, x0, V, dt, every)
        return _cost(xs, F, xd, Qs, Us, dt, every)

    # precondition: z = sqrt(control_dt) v makes the input part of the Hessian ~ U
    s = np.sqrt(dt * every)
    vg = jax.jit(jax.value_and_grad(lambda z: cost_v(z / s)))
    if F_init is None:
        start = np.zeros((K, m))
    else:  # the v that reproduces the open-loop history F_init
        xs0 = rollout(fun, x0, F_init, dt, every)[::every][:K]
        start = np.asarray(F_init - jax.vmap(feedback)(xs0, jnp.arange(K)))
    vg(jnp.asarray(start * s))  # compile outside the timed solve
    n_stab = maxiter if polish_iter <= 0 else max(1, maxiter - polish_iter)
    z, rep = lbfgs(vg, start * s, rel_gtol=rel_gtol, maxiter=n_stab)
    V = z / s
    _, F = stabilised_rollout(fun, feedback, x0, jnp.asarray(V), dt, every)
    rep.message = f"L-BFGS (stabilised coordinates): {rep.message}"
    if polish_iter > 0:  # in the plain open-loop coordinates f
        cost_f = partial(discrete_cost, fun, x0, xd=xd, Q=Qs, U=Us, dt=dt, control_every=every)
        vgf = jax.jit(jax.value_and_grad(lambda z: cost_f(z / s)))
        zf0 = np.asarray(F) * s
        vgf(jnp.asarray(zf0))
        zf, rep2 = lbfgs(vgf, zf0, rel_gtol=rel_gtol, maxiter=polish_iter)
        if rep2.J <= rep.J:
            F = zf / s
            rep = SolverReport(rep.J0, rep2.J, rep.grad_norm0, rep2.grad_norm, rep.iterations + rep2.iterations,
                               rep.evaluations + rep2.evaluations, rep.wall_s + rep2.wall_s, rep2.converged,
                               f"{rep.message}; open-loop polish: {rep2.message}")
    rep.method = "lbfgs"
    return np.asarray(F), rep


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
    (x_end, failed), (xr, fr) = _track(veh, unc, ctrl, jnp.asarray(res.x), f_steps, res.dt)
    if bool(failed):
        raise DivergenceError(f"the optimum tracked by SMC diverged on the '{scn.uncertainty}' plant")
    xr = np.concatenate([np.asarray(xr), np.asarray(x_end)[None]], 0)
    fr = np.asarray(fr)
    out = path_metrics(veh, xr, res.xd[:, n:], res.t)
    out["effort"] = float(res.dt * np.sum(fr**2))
    return out


@partial(jax.jit, static_argnums=5)
def _track(veh, unc, ctrl, xs, f_steps, h):
    """The loop of :func:`closed_loop_tracking` (arrays as arguments: one compilation per shape and step)."""
    n = veh.n_free

    def refpoint(xk, fk):
        nu_s, eta_s = xk[:n], xk[n:]
        eta_dot = C.stack(C.free(veh, C.kinematics(C.full(veh, eta_s), C.full(veh, nu_s))), xk[0])  # J(eta) nu
        nu_dot = nominal_derivative(veh, xk, fk)[:n]
        return RefPoint(eta=eta_s, eta_dot=eta_dot, nu=nu_s, nu_dot=nu_dot)

    def step(carry, k):
        x, fail = carry
        rp = refpoint(xs[k], f_steps[k])
        f = f_steps[k] + smc_force(veh, ctrl, x, rp).f - smc_force(veh, ctrl, xs[k], rp).f
        t = k * h
        x1 = integrate.rk4(lambda y, tt: plant_derivative(veh, unc, tt, y, f), x, h, (t, t + 0.5 * h, t + h))
        fail = fail | ~jnp.all(jnp.isfinite(x1))
        return (jnp.where(fail, x, x1), fail), (x, f)

    return jax.lax.scan(step, (xs[0], jnp.asarray(False)), jnp.arange(f_steps.shape[0]))


# --------------------------------------------------------------------------- output
def result_dataset(res: OptimalResult, scn):
    """The optimum as an xarray Dataset (nominal trajectory, reference, force history, convergence attrs)."""
    import xarray as xr

    veh = scn.vehicle
    n = veh.n_free
    from ...model.terms import ETA_NAMES, NU_NAMES

    names = [NU_NAMES[i] for i in veh.free] + [ETA_NAMES[i] for i in veh.free]
    tc = np.arange(res.F.shape[0]) * res.control_dt
    rep = res.report
    attrs = dict(
        scenario=res.scenario, q_scale=res.q_scale, u_scale=res.u_scale, dt=res.dt, control_dt=res.control_dt,
        J=rep.J, J_smc_history=rep.J0, J_smc_closed_loop=res.J_smc_closed_loop, grad_norm=rep.grad_norm,
        grad_norm0=rep.grad_norm0, iterations=rep.iterations, evaluations=rep.evaluations, wall_s=rep.wall_s,
        converged=int(rep.converged), solver_message=rep.message, method=rep.method, newton_decrement=rep.decrement,
        grad_norm_v=rep.grad_norm_v, model="nominal (SPEC §2), RK4, f held per control step",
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
