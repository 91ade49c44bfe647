"""The optimal reference (docs/studies.md): the open-loop force history minimising the paper's cost.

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

Modules: :mod:`.problem` (the discrete problem, the solvers' defaults, :class:`OptimalResult`),
:mod:`.ddp`, :mod:`.lbfgs`, :mod:`.tracking` (the SMC start, the optimum tracked on the plant);
the optimum as a dataset is :func:`sosmc.io.results.optimal_dataset`.
"""

from __future__ import annotations

from functools import partial
from typing import Callable

import jax
import numpy as np

from ..._jax import jnp
from ...errors import ConfigError
from ...model.plant import nominal_derivative
from ...model.reference import reference_point
from .ddp import DDP, _ddp_kernels
from .lbfgs import _solve_lbfgs, lbfgs
from .problem import (DEFAULT_DT, METHODS, SOLVER_DEFAULTS, OptimalResult, SolverReport, SolverSettings, _cost,
                      _problem, discrete_cost, path_metrics, rk4, rollout, stabilised_rollout)
from .tracking import _smc_feedback, closed_loop_tracking, smc_history, smc_start

__all__ = [
    "DDP", "DEFAULT_DT", "METHODS", "OptimalResult", "SOLVER_DEFAULTS", "SolverReport", "SolverSettings",
    "closed_loop_tracking", "ddp_solver", "discrete_cost", "lbfgs", "optimal", "path_metrics", "rk4", "rollout",
    "smc_history", "stabilised_rollout",
]


def ddp_solver(scn, dt: float = DEFAULT_DT, control_dt: float | None = None) -> DDP:
    """A :class:`DDP` on the scenario's nominal model; reusable across Q, U and start histories
    (``control_dt`` None: ``dt``)."""
    control_dt = dt if control_dt is None else control_dt
    every = int(round(control_dt / dt))
    return DDP(nominal_derivative, dt, every, params=scn.vehicle)


def optimal(scn, *, q_scale: float = 1.0, u_scale: float = 1.0, Q=None, U=None, dt: float = DEFAULT_DT,
            control_dt: float | None = None, method: str = "ddp", maxiter: int | None = None, tol: float = 1e-13,
            rel_gtol: float = 1e-6, polish_iter: int | None = None, F_init=None, closed_loop_check: bool = True,
            solver: DDP | None = None, progress: Callable[[str], None] | None = None) -> OptimalResult:
    """Solve the optimal-reference problem (docs/studies.md) for a scenario: min over piecewise-constant f of the discrete Eq. 20 (Q, U scaled by
    ``q_scale``, ``u_scale``), nominal model, RK4 at ``dt``, f on a ``control_dt`` grid (None: ``dt``), from
    the SMC history.

    The start is the SMC run's force history (SMC of Eq. 16-19 sampled every ``control_dt`` on the
    nominal plant), or ``F_init`` (K, m), another open-loop history (the frontier's homotopy).

    ``method="ddp"`` (default): :class:`DDP` until the Newton decrement is <= ``tol`` |J| (at most
    ``maxiter`` iterations); ``solver`` reuses a compiled :func:`ddp_solver`.
    ``method="lbfgs"``: L-BFGS in SMC-stabilised coordinates f_k = v_k + f_SMC(x(t_k), x_d(t_k))
    (:func:`stabilised_rollout`; v = 0 *is* the SMC history) until max|g| <= ``rel_gtol`` max|g0|,
    with ``polish_iter`` of its ``maxiter`` iterations spent in the plain f coordinates. ``maxiter`` and
    ``polish_iter`` None: the method's :data:`SOLVER_DEFAULTS`.
    It is kept for comparison: on the 200 s lawn-mower it does not converge in thousands of
    iterations (the problem is too badly conditioned), where DDP converges in tens.

    Either way J is the discrete J of the returned open-loop history and ``report.grad_norm`` is
    |dJ/df| by the exact discrete adjoint. With ``closed_loop_check`` the optimum is also run on the
    scenario's plant (:func:`closed_loop_tracking`).
    """
    if method not in METHODS:
        raise ConfigError(f"unknown method '{method}'; choose from {', '.join(METHODS)}")
    if scn.realism():
        raise ConfigError(f"scenario '{scn.name}' has {', '.join(scn.realism())}, but the optimum is the ideal "
                          "loop's (nominal model, exact state, still water, f applied as B f); remove them for it")
    control_dt = dt if control_dt is None else control_dt
    settings = SOLVER_DEFAULTS[method]
    maxiter = settings.maxiter if maxiter is None else int(maxiter)
    polish_iter = settings.polish_iter if polish_iter is None else int(polish_iter)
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
    F_smc = smc_start(scn, ctrl, x0, dt, every, K)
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
    held = np.repeat(F, every, axis=0)  # the force over each RK4 step; its power at the step's start, as the loop
    nom["mechanical_work_J"] = float(dt * np.sum(np.abs(np.einsum("km,nm,kn->k", held, np.asarray(veh.B_r),
                                                                    xs[:-1, :n]))))
    nom["J"] = rep.J
    res = OptimalResult(scn.name, q_scale, u_scale, dt, control_dt, t, xs, np.asarray(xd), F, F_smc, rep, J_cl, nom)
    if closed_loop_check:
        res.closed_loop_metrics = closed_loop_tracking(scn, res)
    return res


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
