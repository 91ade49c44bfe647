"""Nonlinear model-predictive control: receding-horizon DDP on the nominal model (docs/control.md, "Nonlinear MPC").

At each control instant the controller solves, from the measured state x, the discrete Eq. 20 over a
horizon of K steps of h (f held over each RK4 step of h; trapezoidal state cost on the nodes, exact
input cost, as in :mod:`sosmc.studies.optimal`)::

    J = 1/2 sum_k [ w_k (x_k - x_d,k)' Q (x_k - x_d,k) + h f_k' U f_k ] + 1/2 w_K (x_K - x_d,K)' Q (...)

with x_d at the horizon's nodes read from the loop (``lookahead = (K, h)``, ``ctx.ahead(j)``), on the
*nominal* model (the plant is the uncertain one; the MPC does not know it). The solver is a capped
number of Gauss-Newton DDP (iLQR) iterations, traced (``lax.while_loop``): backward Riccati pass on
the RK4 step's Jacobians (``jax.jacfwd``, vmapped over the horizon), forward pass of the local policy
f = f̄ + α k + K (x - x̄) clamped to the force box, backtracking line search on the true J. It is the
Gauss-Newton pass of :class:`sosmc.studies.optimal.DDP` (the layer contract keeps the controllers
below the studies, so the pass is written here again); on a linear model with a quadratic cost one
iteration is the Riccati solution, exactly.

The warm start: the controller's state is the force sequence (K, m); ``plan`` shifts it by one
control interval (``shift`` MPC steps, the last force repeated), iterates from the measured x and
stores the new sequence; ``output`` applies its first force. The first instant (k = 0) runs
``first_iterations`` from zero forces.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax

from .._jax import jnp
from ..errors import ConfigError
from ..model import integrators
from ..model.plant import nominal_derivative
from .protocol import Context, Output

ALPHAS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)   # the line search's steps
MAX_ITERATIONS = 50                           # a cap on ``iterations`` and ``first_iterations`` per solve
DEFAULTS = dict(horizon=5.0, dt=0.1, iterations=3, first_iterations=10, q_scale=1.0)


@dataclasses.dataclass(frozen=True)
class NMPCSettings:
    """The ``[nmpc]`` table of a scenario (docs/scenarios.md): horizon and step (s), DDP iterations per
    control instant (and at the first one), the scale on the scenario's Q, an optional box |f_i| <= limit_i."""

    horizon: float = DEFAULTS["horizon"]
    dt: float = DEFAULTS["dt"]
    iterations: int = DEFAULTS["iterations"]
    first_iterations: int = DEFAULTS["first_iterations"]
    q_scale: float = DEFAULTS["q_scale"]
    force_limit: tuple[float, ...] | None = None
    shrinking: bool = False


    def to_dict(self) -> dict:
        d = dict(horizon=self.horizon, dt=self.dt, iterations=self.iterations,
                 first_iterations=self.first_iterations, q_scale=self.q_scale)
        if self.force_limit is not None:
            d["force_limit"] = list(self.force_limit)
        if self.shrinking:
            d["shrinking"] = True
        return d


@dataclasses.dataclass(frozen=True)
class NMPC:
    """Receding-horizon DDP (a pytree: Q, U and the force box ``lo``, ``hi`` can be batched with vmap).

    Static: ``steps`` K and ``dt`` h of the horizon, ``iterations`` per instant (``first_iterations``
    at k = 0), ``shift`` the control interval in MPC steps (the warm start's shift; the loop's
    ``control_every`` must be ``shift * dt / scenario dt``), ``model(veh, x, f)`` the prediction model
    (None: :func:`~sosmc.model.plant.nominal_derivative`), ``t_end`` (s, None: a receding horizon) the end of
    a shrinking horizon: the state cost stops at t_end (its node weighted h/2), the open-loop problem's end.
    """

    Q: jax.Array
    U: jax.Array
    lo: jax.Array
    hi: jax.Array
    steps: int = dataclasses.field(default=50, metadata=dict(static=True))
    dt: float = dataclasses.field(default=0.1, metadata=dict(static=True))
    iterations: int = dataclasses.field(default=3, metadata=dict(static=True))
    first_iterations: int = dataclasses.field(default=10, metadata=dict(static=True))
    shift: int = dataclasses.field(default=1, metadata=dict(static=True))
    model: Callable | None = dataclasses.field(default=None, metadata=dict(static=True))
    t_end: float | None = dataclasses.field(default=None, metadata=dict(static=True))

    kind = "nmpc"
    GAINS = ("Q", "U", "lo", "hi")
    has_rate = False

    def replace(self, **changes) -> "NMPC":
        return dataclasses.replace(self, **changes)

    @property
    def control_dt(self) -> float:
        """The control interval the warm start assumes (s): the loop's default for this controller."""
        return self.shift * self.dt

    # -- the controller protocol (sosmc.control.protocol)
    @property
    def lookahead(self):
        return (self.steps, self.dt)

    def init(self, veh, x0):
        return jnp.zeros((self.steps, self.U.shape[0]), dtype=x0.dtype)

    def plan(self, veh, ctx: Context, x, state):
        F = warm_start(state, self.shift, self.lo, self.hi)
        xd = jax.vmap(lambda j: ctx.ahead(j).x)(jnp.arange(self.steps + 1))
        n_iter = jnp.where(jnp.asarray(ctx.k) == 0, self.first_iterations, self.iterations)
        w = None if self.t_end is None else node_weights(self.steps, self.dt, ctx.t, self.t_end)
        F, _ = solve(self._fun(veh), x, F, xd, self.Q, self.U, self.lo, self.hi, self.dt, n_iter, w=w)
        return F

    def output(self, veh, ctx: Context, x, state) -> Output:
        f = state[0]
        z = jnp.zeros_like(f)
        return Output(f, z, z, z, jnp.zeros(x.shape[0] // 2, dtype=x.dtype), jnp.zeros_like(x))

    def rate(self, veh, x, state, x_d):
        return None

    def update(self, veh, state, k, dt):
        return state

    def _fun(self, veh):
        model = self.model or nominal_derivative
        return lambda x, f: model(veh, x, f)


jax.tree_util.register_dataclass(NMPC, data_fields=["Q", "U", "lo", "hi"],
                                 meta_fields=["steps", "dt", "iterations", "first_iterations", "shift", "model",
                                              "t_end"])


def make_nmpc(Q, U, settings: NMPCSettings, control_dt: float | None = None, model=None,
              t_final: float | None = None) -> NMPC:
    """An :class:`NMPC` from the scenario's Q (scaled by ``q_scale``), U and its ``[nmpc]`` settings;
    ``control_dt`` the loop's control interval (None: the MPC step), a whole multiple of ``settings.dt``;
    ``t_final`` the run's end, where a ``shrinking`` horizon ends."""
    s = settings
    steps = int(round(s.horizon / s.dt))
    control_dt = s.dt if control_dt is None else control_dt
    shift = int(round(control_dt / s.dt))
    if shift < 1 or abs(control_dt - shift * s.dt) > 1e-9 * control_dt:
        raise ConfigError(f"'control_dt' = {control_dt:g} s must be a whole multiple of 'nmpc.dt' = {s.dt:g} s "
                          "(the warm start shifts the force sequence by whole MPC steps)")
    if shift >= steps:
        raise ConfigError(f"'control_dt' = {control_dt:g} s must be shorter than 'nmpc.horizon' = {s.horizon:g} s")
    U = jnp.asarray(U, dtype=float)
    m = U.shape[0]
    if s.force_limit is None:
        lim = jnp.full(m, jnp.inf)
    else:
        lim = jnp.asarray(s.force_limit, dtype=float)
    return NMPC(Q=s.q_scale * jnp.asarray(Q, dtype=float), U=U, lo=-lim, hi=lim, steps=steps, dt=float(s.dt),
                iterations=int(s.iterations), first_iterations=int(s.first_iterations), shift=shift, model=model,
                t_end=float(t_final) if s.shrinking and t_final is not None else None)


def warm_start(F, shift: int, lo=None, hi=None):
    """The previous sequence shifted by ``shift`` steps, its last force repeated (clamped to the box)."""
    K = F.shape[0]
    idx = jnp.minimum(jnp.arange(K) + shift, K - 1)
    F = F[idx]
    return F if lo is None else jnp.clip(F, lo, hi)


# one RK4 step with f held, the optimum's (sosmc.studies.optimal.rk4): its stages a scan over one traced copy of the
# model, which XLA compiles in under half the time of four copies
_rk4 = integrators.rk4_held


def _weights(K: int, h: float):
    w = jnp.full(K + 1, h)
    return w.at[0].set(0.5 * h).at[-1].set(0.5 * h)


def node_weights(K: int, h: float, t, t_end: float):
    """Trapezoidal weights of the nodes t + k h, k = 0..K, of a horizon cut at t_end (h/2 there, 0 beyond)."""
    s = jnp.asarray(t) + jnp.arange(K + 1) * h
    eps = 1e-6 * h
    w = jnp.where(s < t_end - eps, h, jnp.where(s < t_end + eps, 0.5 * h, 0.0))
    return w.at[0].set(jnp.minimum(w[0], 0.5 * h)).at[-1].set(jnp.minimum(w[-1], 0.5 * h))


def horizon_cost(fun, x0, F, xd, Q, U, h, w=None):
    """The discrete Eq. 20 over the horizon (:func:`sosmc.studies.optimal.discrete_cost` with control_every 1);
    ``w`` the nodes' weights (None: trapezoidal, h/2 at both ends)."""
    xs = _rollout(fun, x0, F, h)
    return _cost(xs, F, xd, Q, U, h, w)


def _rollout(fun, x0, F, h):
    def body(x, f):
        y = _rk4(fun, x, f, h)
        return y, y

    _, xs = jax.lax.scan(body, x0, F)
    return jnp.concatenate([x0[None], xs], 0)


def _cost(xs, F, xd, Q, U, h, w=None):
    e = xs - xd
    w = _weights(F.shape[0], h) if w is None else w
    return 0.5 * (jnp.sum(w * jnp.einsum("ti,ij,tj->t", e, Q, e)) + h * jnp.einsum("ki,ij,kj->", F, U, F))


def _backward(fun, xs, F, xd, Q, U, h, w=None):
    """The Gauss-Newton DDP backward pass (the Riccati recursion of the linearised problem)."""
    Qs = 0.5 * (Q + Q.T)
    Us = 0.5 * (U + U.T)
    w = _weights(F.shape[0], h) if w is None else w
    A, B = jax.vmap(jax.jacfwd(lambda x, f: _rk4(fun, x, f, h), argnums=(0, 1)))(xs[:-1], F)
    e = xs - xd
    Vx, Vxx = w[-1] * (Qs @ e[-1]), w[-1] * Qs

    def body(carry, inp):
        Vx, Vxx = carry
        A, B, ek, wk, f = inp
        Qx = wk * (Qs @ ek) + A.T @ Vx
        Qu = h * (Us @ f) + B.T @ Vx
        Qxx = wk * Qs + A.T @ Vxx @ A
        Quu = h * Us + B.T @ Vxx @ B
        Qux = B.T @ Vxx @ A
        L = jnp.linalg.cholesky(0.5 * (Quu + Quu.T))
        kk = -jax.scipy.linalg.cho_solve((L, True), Qu)
        KK = -jax.scipy.linalg.cho_solve((L, True), Qux)
        Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
        Vxx = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
        return (Vx, 0.5 * (Vxx + Vxx.T)), (kk, KK, kk @ Qu, 0.5 * kk @ Quu @ kk)

    _, (kk, KK, d1, d2) = jax.lax.scan(body, (Vx, Vxx), (A, B, e[:-1], w[:-1], F), reverse=True)
    return kk, KK, jnp.sum(d1), jnp.sum(d2)


def _forward(fun, x0, xs, F, kk, KK, alpha, lo, hi, h):
    """The local policy's rollout f = f̄ + α k + K (x - x̄), clamped to [lo, hi]: states and forces."""

    def body(x, inp):
        xb, fb, k, Kg = inp
        f = jnp.clip(fb + alpha * k + Kg @ (x - xb), lo, hi)
        y = _rk4(fun, x, f, h)
        return y, (y, f)

    _, (ys, Fn) = jax.lax.scan(body, x0, (xs[:-1], F, kk, KK))
    return jnp.concatenate([x0[None], ys], 0), Fn


def solve(fun, x0, F, xd, Q, U, lo, hi, h, iterations, tol: float = 1e-12, w=None):
    """Up to ``iterations`` (traced) Gauss-Newton DDP iterations of the horizon problem from F (K, m).

    Stops early when the predicted decrease is <= ``tol`` |J| or no step of the line search lowers J.
    ``w``: the nodes' weights (None: trapezoidal). Returns (F, J). Jit-, vmap- and scan-safe (``lax.while_loop``)."""
    F = jnp.clip(F, lo, hi)
    xs = _rollout(fun, x0, F, h)
    J = _cost(xs, F, xd, Q, U, h, w)
    alphas = jnp.asarray(ALPHAS)

    def iteration(carry):
        it, F, xs, J, _ = carry
        kk, KK, d1, d2 = _backward(fun, xs, F, xd, Q, U, h, w)
        small = -d1 <= tol * jnp.maximum(1.0, jnp.abs(J))

        def try_alpha(c):
            i, _, _, _, _ = c
            a = alphas[i]
            xn, Fn = _forward(fun, x0, xs, F, kk, KK, a, lo, hi, h)
            Jn = _cost(xn, Fn, xd, Q, U, h, w)
            expected = -(a * d1 + a * a * d2)
            ok = jnp.isfinite(Jn) & (Jn < J) & (J - Jn > 1e-4 * jnp.maximum(expected, 0.0))
            return i + 1, xn, Fn, Jn, ok

        i0 = (jnp.asarray(0), xs, F, J, jnp.asarray(False))
        _, xn, Fn, Jn, ok = jax.lax.while_loop(lambda c: (c[0] < len(ALPHAS)) & ~c[4] & ~small, try_alpha, i0)
        take = ok & ~small
        F = jnp.where(take, Fn, F)
        xs = jnp.where(take, xn, xs)
        J = jnp.where(take, Jn, J)
        return it + 1, F, xs, J, ~take

    carry = (jnp.asarray(0), F, xs, J, jnp.asarray(False))
    _, F, _, J, _ = jax.lax.while_loop(lambda c: (c[0] < iterations) & ~c[4], iteration, carry)
    return F, J
