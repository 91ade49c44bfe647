"""The discrete problem of :mod:`sosmc.studies.optimal` (the NLP that is solved) and its results.

f piecewise constant on the control grid, the state propagated by RK4 with f held over each
step, the trapezoidal state cost on the RK4 nodes plus the exact input cost of the held f
(Eq. 20 discretised); the scenario's set-up (x_d on the nodes, Q and U); the solvers' report
and default settings; the metrics of a trajectory and :class:`OptimalResult`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import numpy as np

from ..._jax import jnp
from ...errors import ConfigError
from ...model.reference import reference_point
from ...model import integrators as integrate
from ...sim.metrics import path_statistics


# --------------------------------------------------------------------------- the solvers' defaults
@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """The default iteration caps of one solver of :func:`sosmc.studies.optimal.optimal` (the library and
    the CLI's ``--maxiter``, ``--polish``, ``--opt-maxiter`` read them from :data:`SOLVER_DEFAULTS`)."""

    maxiter: int            # iterations in all
    polish_iter: int = 0    # L-BFGS: of those, the last ones in the plain f coordinates


SOLVER_DEFAULTS = {
    "ddp": SolverSettings(maxiter=200),                     # converges in tens (the lawn-mower: 21)
    "lbfgs": SolverSettings(maxiter=1000, polish_iter=300),  # kept for comparison; rarely converges
}
METHODS = tuple(SOLVER_DEFAULTS)
DEFAULT_DT = 0.1  # RK4 step (and, by default, force grid) of the optimum (s)


# --------------------------------------------------------------------------- the discrete problem
rk4 = integrate.rk4_held  # one classical RK4 step of x' = fun(x, f) with f held over the step (zero-order hold)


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
    from ...sim.loop import check_multiple, check_steps

    if not dt > 0 or not control_dt > 0:
        raise ConfigError(f"dt and control_dt must be > 0 (got {dt:g}, {control_dt:g})")
    if not q_scale > 0 or not u_scale > 0:
        raise ConfigError(f"--q and --u must be > 0 (got {q_scale:g}, {u_scale:g})")
    check_multiple(control_dt, dt, "control_dt")
    check_multiple(scn.t_final, control_dt, "t_final")
    check_steps(scn.t_final, dt)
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


def path_metrics(veh, x, xd_eta, t) -> dict:
    """Path / yaw errors of a trajectory sampled at nodes ``t`` (:func:`sosmc.sim.metrics.path_statistics`)."""
    return path_statistics(veh, x, xd_eta, t)