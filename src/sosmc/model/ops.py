"""The model's small array API for controllers and the loop (Eq. 1-2 on the free DOFs).

Arrays in, arrays out; behind it the component form of :mod:`sosmc.model._components`,
so a compiled closed loop stays one fused elementwise program (no dot kernels, no
gathers or scatters: see that module). Vectors are free-DOF arrays of shape (n, ...).
"""

from __future__ import annotations

import functools

import jax
from jax import lax
from jax.custom_batching import custom_vmap

from .._jax import jnp
from . import _components as C
from . import elementary


def matvec(A, v):
    """A v for a small matrix array A, entry by entry (no dot kernel)."""
    return C.stack(C.mv(A, C.comps(v)), v[0])


def dot(a, b):
    """a' b of two vectors, entry by entry."""
    return C.dot(C.comps(a), C.comps(b))


def cond(pred, true_fun, false_fun, *operands):
    """``lax.cond(pred, true_fun, false_fun, *operands)``, whose batched form leaves what the runs share unbatched.

    Under ``vmap`` with a per-run ``pred``, ``lax.cond`` computes both branches and selects, after broadcasting
    every operand, and every value its branches close over, to one copy per run, at every call (in a loop: at
    every step). Here the branches see each operand as it is, shared or batched: where no run's ``pred`` holds,
    ``false_fun`` alone runs (on the CPU; an accelerator always runs both); else both run on the batch and each
    run takes its own branch's result (the values ``lax.cond``'s select gives, to the bit). A shared ``pred``
    branches once for the batch, at each level of nested ``vmap``. Traced values the branches close over are
    passed to them as operands (:func:`_hoisted`). The derivative is the taken branch's (the other's sees zero
    tangents, so that its infinities do not reach a gradient).
    """
    (true_fun, false_fun), extra = _hoisted((true_fun, false_fun), operands)
    return _cond(true_fun, false_fun)(pred, *operands, *extra)


def _hoisted(funs, operands):
    """The functions, and the traced values they close over, as functions of (*operands, *those values).

    A batching rule sees only its operands: a closed-over value batched by ``vmap`` would reach the branches
    unbatched, and JAX stops with a bare assertion. Each function is traced once on the operands; where none
    closes over a traced value, the functions come back as they are, with no extra operands."""
    traced = [jax.make_jaxpr(fun, return_shape=True)(*operands) for fun in funs]
    flags = [[isinstance(c, jax.core.Tracer) for c in closed.consts] for closed, _ in traced]
    if not any(map(any, flags)):
        return funs, ()
    extra, out = [], []
    for fun, (closed, shape), hoist in zip(funs, traced, flags):
        first = len(operands) + len(extra)
        extra += [c for c, h in zip(closed.consts, hoist) if h]

        def converted(*args, closed=closed, tree=jax.tree_util.tree_structure(shape), hoist=hoist, first=first):
            given = iter(args[first:])
            consts = [next(given) if h else c for c, h in zip(closed.consts, hoist)]
            flat = jax.core.eval_jaxpr(closed.jaxpr, consts, *jax.tree_util.tree_leaves(args[:len(operands)]))
            return jax.tree_util.tree_unflatten(tree, flat)

        out.append(functools.wraps(fun)(converted))
    return tuple(out), tuple(extra)


def _cond(true_fun, false_fun):
    def plain(pred, *operands):
        return lax.cond(pred, true_fun, false_fun, *operands)

    shared = custom_vmap(plain)

    @shared.def_vmap
    def batched(axis_size, in_batched, pred, *operands):
        axes = tuple(jax.tree_util.tree_map(lambda b: 0 if b else None, b) for b in in_batched[1:])
        each = lambda fun: jax.vmap(fun, in_axes=axes, axis_size=axis_size)  # noqa: E731  (outputs batched)
        if not in_batched[0]:
            out = cond(pred, each(true_fun), each(false_fun), *operands)
        else:
            def both(p, *ops):  # p: an operand, not closed over (an outer vmap may batch it)
                t, f = each(true_fun)(*ops), each(false_fun)(*ops)
                return jax.tree_util.tree_map(lambda a, b: _where(p, a, b), t, f)

            # on an accelerator a branch in a loop may bring its predicate to the host: both run there
            if elementary.branch_pays():
                out = cond(jnp.any(pred), both, lambda p, *ops: each(false_fun)(*ops), pred, *operands)
            else:
                out = both(pred, *operands)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    differentiable = jax.custom_jvp(shared)

    @differentiable.defjvp
    def tangent(primals, tangents):
        pred, *operands = primals
        taken = jnp.asarray(pred) != 0
        outs = []
        for fun, keep in ((true_fun, taken), (false_fun, ~taken)):
            masked = jax.tree_util.tree_map(lambda t: t if _float0(t) else _where(keep, t, jnp.zeros_like(t)),
                                            tuple(tangents[1:]))
            outs.append(jax.jvp(fun, tuple(operands), masked)[1])
        pick = lambda a, b: a if _float0(a) else _where(taken, a, b)  # noqa: E731
        return shared(*primals), jax.tree_util.tree_map(pick, *outs)

    return differentiable


def _float0(t) -> bool:
    """Whether t is the tangent of an integer or boolean value (dtype float0: nothing to select)."""
    return jnp.result_type(t) == jax.dtypes.float0


def _where(pred, a, b):
    """a where ``pred`` (a scalar, or one per run along a's first axis), else b."""
    return jnp.where(jnp.reshape(pred, jnp.shape(pred) + (1,) * (jnp.ndim(a) - jnp.ndim(pred))), a, b)


def forces(veh, x, smooth: bool = False, v_c=None):
    """n(nu, eta) = C(nu) nu + D(nu) nu + g(eta) of the nominal model on the free DOFs (Eq. 1); ``smooth``: D_mod;
    ``v_c``: in an NED current (3, m/s), the hydrodynamic terms on the relative velocity (docs/realism.md)."""
    n = veh.n_free
    nu, att = C.full(veh, x[:n]), C.attitude(C.full(veh, x[n:]))
    nu_c = None if v_c is None else C.body_current(att, v_c)
    return C.stack(C.nominal_terms(veh, nu, att, smooth, nu_c).n, x[0])


def eta_rate(veh, x):
    """eta' = J(eta) nu on the free DOFs (Eq. 2)."""
    n = veh.n_free
    return C.stack(C.free(veh, C.kinematics(C.attitude(C.full(veh, x[n:])), C.full(veh, x[:n]))), x[0])


def pose_errors(veh, x, eta_d):
    """(|p - p_d| in m, wrapped |psi - psi_d| in rad, |x - x_d| in m) at one instant (docs/metrics.md)."""
    n = veh.n_free
    eta, ref = C.full(veh, x[n:]), C.full(veh, eta_d)
    d = [C.sub(eta[i], ref[i]) for i in range(3)]
    dpsi = C.sub(eta[5], ref[5])
    yaw = elementary.wrapped_abs(dpsi)
    return jnp.sqrt(C.dot(d, d)), yaw, jnp.abs(d[0])


def body_velocity(veh, eta, eta_dot):
    """nu = J_r(eta)^-1 eta' on the free DOFs (Eq. 2 inverted; J is block diagonal, R and T)."""
    return jnp.stack(C.inverse_kinematics(veh, C.attitude(C.full(veh, eta)), C.full(veh, eta_dot)))
