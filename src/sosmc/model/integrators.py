"""Classical fourth-order Runge-Kutta, the one integrator of the compiled loops (docs/numerics.md)."""

from __future__ import annotations

import jax

from .._jax import jnp
from ._components import comps


def rk4(fun, y, h, stage_args, components: bool = False):
    """One RK4 step of y' = fun(y, arg) on a pytree state; ``stage_args`` are the arguments at t, t + h/2, t + h.

    The four stages run as a ``lax.scan`` over one traced copy of ``fun``: a quarter of the
    code to compile, the same arithmetic in the same order as y + h/6 (k1 + 2 k2 + 2 k3 + k4). The scan
    carries the next stage's point y + c k (made once, where XLA would otherwise compute it in every fusion
    that reads it) and the weighted sum of the slopes.
    ``components``: the stages carry each array's components (along its first axis) as arrays of their own, and
    ``fun`` sees the arrays stacked again. The arithmetic is the same; under ``vmap`` each component is then one
    array of runs, where a stacked state would be transposed at every stage (BENCHMARKS.md, nineteenth round).
    """
    a0, am, a1 = stage_args
    tm = jax.tree_util.tree_map
    pack, unpack = (_split_components, _join_components) if components else (_same, _same)
    args = tm(lambda p, q, r: jnp.stack([p, q, q, r]), a0, am, a1)
    # (weight, the next stage's step from y)
    coef = jnp.array([[1.0, 0.5 * h], [2.0, 0.5 * h], [2.0, h], [1.0, 0.0]])
    y_p = pack(y)

    def stage(carry, inp):
        z, acc = carry
        (w, c), arg = inp
        k = pack(fun(unpack(z), arg))
        return (tm(lambda a, b: a + c * b, y_p, k), tm(lambda s, b: s + w * b, acc, k)), None

    zeros = tm(jnp.zeros_like, y_p)
    z0 = tm(lambda a, b: a + 0.0 * b, y_p, zeros)  # the first stage's point, y + 0 k, as the other stages'
    (_, acc), _ = jax.lax.scan(stage, (z0, zeros), ((coef[:, 0], coef[:, 1]), args))
    return unpack(tm(lambda a, s: a + (h / 6.0) * s, y_p, acc))


class _Components(tuple):
    """An array's components along its first axis, kept apart (a pytree node: its components are the leaves)."""


jax.tree_util.register_pytree_node(_Components, lambda c: (tuple(c), None), lambda _, parts: _Components(parts))


def _same(tree):
    return tree


def _split_components(tree):
    """Every array of ``tree`` with a first axis as its components along it (:func:`_join_components` undoes it)."""

    def split(a):
        a = jnp.asarray(a)
        return _Components(comps(a)) if a.ndim and a.shape[0] else a

    return jax.tree_util.tree_map(split, tree)


def _join_components(tree):
    """The arrays of :func:`_split_components` stacked again."""
    return jax.tree_util.tree_map(lambda c: jnp.stack(c) if isinstance(c, _Components) else c, tree,
                                  is_leaf=lambda c: isinstance(c, _Components))


def rk4_held(fun, x, f, h):
    """One RK4 step of x' = fun(x, f) with f held over the step (zero-order hold): the step of the optimum's
    discrete problem and of the NMPC's horizon."""
    z = jnp.zeros(())
    return rk4(lambda y, _: fun(y, f), x, h, (z, z, z))


# Dormand-Prince 5(4), the 6 stages and 5th-order weights of Simulink's fixed-step ode5 (docs/numerics.md)
ODE5_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0)
ODE5_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
)
ODE5_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)


def ode5(fun, y, h, stage_args):
    """One fixed step of Dormand-Prince's 5th-order method (Simulink ode5) of y' = fun(y, arg) on a pytree.

    ``stage_args``: the 6 arguments at t + c_i h, c = (0, 1/5, 3/10, 4/5, 8/9, 1) (:data:`ODE5_C`), as a
    sequence or a pytree with a leading axis of 6. The stages run as a ``lax.scan`` over one traced copy
    of ``fun`` (a sixth of the code to compile); stage i starts from y + h sum_j a_ij k_j.
    """
    tm = jax.tree_util.tree_map
    A = jnp.array([list(row) + [0.0] * (6 - len(row)) for row in ODE5_A])
    args = tm(lambda *a: jnp.stack([jnp.asarray(v, dtype=float) for v in a]), *stage_args) \
        if isinstance(stage_args, (list, tuple)) else stage_args
    ks0 = tm(lambda a: jnp.zeros((6,) + jnp.shape(a), jnp.result_type(a, float)), y)

    def stage(ks, inp):
        i, arg = inp
        yi = tm(lambda a, k: a + h * jnp.tensordot(A[i], k, axes=1), y, ks)
        k = fun(yi, arg)
        return tm(lambda K, kk: K.at[i].set(kk), ks, k), None

    ks, _ = jax.lax.scan(stage, ks0, (jnp.arange(6), args))
    b = jnp.asarray(ODE5_B)
    return tm(lambda a, k: a + h * jnp.tensordot(b, k, axes=1), y, ks)
