"""Differential dynamic programming, the default solver of :mod:`sosmc.studies.optimal`."""

from __future__ import annotations

import functools
import time
from functools import partial
from typing import Callable

import jax
import numpy as np

from ..._jax import jnp
from ...errors import ConfigError, DivergenceError
from .problem import SOLVER_DEFAULTS, SolverReport, discrete_cost, rk4, rollout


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

    def solve(self, x0, F0, xd, Q, U, *, maxiter: int = SOLVER_DEFAULTS["ddp"].maxiter, tol: float = 1e-13,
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
        if not np.isfinite(g0):
            raise ConfigError(f"the cost's gradient is not finite at the start (J = {J0:.3g}, |dJ/df| = {g0}): the "
                              "weights are too large for float64; use smaller --q / --u (Q and U of Eq. 20)")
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
