"""Classical fourth-order Runge-Kutta, the one integrator of the compiled loops (SPEC §10)."""

from __future__ import annotations

import jax

from .._jax import jnp


def rk4(fun, y, h, stage_args):
    """One RK4 step of y' = fun(y, arg) on a pytree state; ``stage_args`` are the arguments at t, t + h/2, t + h.

    The four stages run as a ``lax.scan`` over one traced copy of ``fun``: a quarter of the
    code to compile, the same arithmetic in the same order as y + h/6 (k1 + 2 k2 + 2 k3 + k4).
    """
    a0, am, a1 = stage_args
    tm = jax.tree_util.tree_map
    args = tm(lambda p, q, r: jnp.stack([p, q, q, r]), a0, am, a1)
    coef = jnp.array([[0.0, 1.0], [0.5 * h, 2.0], [0.5 * h, 2.0], [h, 1.0]])  # (step from y, weight)

    def stage(carry, inp):
        k_prev, acc = carry
        (c, w), arg = inp
        k = fun(tm(lambda a, b: a + c * b, y, k_prev), arg)
        return (k, tm(lambda s, b: s + w * b, acc, k)), None

    zeros = tm(jnp.zeros_like, y)
    (_, acc), _ = jax.lax.scan(stage, (zeros, zeros), ((coef[:, 0], coef[:, 1]), args))
    return tm(lambda a, s: a + (h / 6.0) * s, y, acc)
