"""L-BFGS (scipy) on the discrete problem of :mod:`sosmc.studies.optimal`: kept for comparison."""

from __future__ import annotations

import time
from functools import partial
from typing import Callable

import jax
import numpy as np

from ..._jax import jnp
from .problem import SOLVER_DEFAULTS, SolverReport, _cost, discrete_cost, rollout, stabilised_rollout


def lbfgs(value_and_grad: Callable, z0: np.ndarray, *, rel_gtol: float = 1e-6,
          maxiter: int = SOLVER_DEFAULTS["lbfgs"].maxiter,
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
