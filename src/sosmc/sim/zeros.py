"""The JAX loop without the arithmetic that the exact zeros of its shared inputs annihilate.

A vehicle's added-mass and damping matrices, the input matrix and the cost weights Q and U are mostly
zeros (the AUV-150's 6 x 6 x 6 Coriolis table has 192 of its 216 entries zero, a diagonal Q 90 of 100).
The component form of the model (:mod:`sosmc.model._components`) skips a product only where a factor is
a zero known while tracing, and these matrices arrive as arguments, so XLA would multiply and add
their zeros at every stage of every step. :func:`evaluate` evaluates the traced program (its jaxpr)
again with the exact zeros of such inputs known: a product with a known zero is a known zero, a sum
drops it, and whatever fed only such products is never computed. The compiled C loop does the same
when it writes its code (:mod:`sosmc.sim.native`); this is its counterpart for XLA.

The zeros are read from the values a call is given (:func:`zero_masks`), so a vehicle or gains with
other zeros get their own program; values that differ between the runs of a batch, and large arrays (a
tabulated reference), are left as they are. The departures from the arithmetic as written are the
compiled loop's (docs/numerics.md): a known zero times an infinity or a NaN is zero, and an exactly zero
result may be +0 where the plain program has -0, except in the operands of ``atan2`` (a heading's branch
cut), which are the plain program's. The evaluation is for running the program, not for differentiating
it (``custom_jvp`` rules are inlined); :class:`Specialised` differentiates the plain one.
"""

from __future__ import annotations

import functools
import logging
import threading

import jax
import numpy as np
from jax import lax

log = logging.getLogger(__name__)
PROGRAMS = 64  # specialised programs kept per function
SMALL = 256  # shared float64 inputs of at most this many elements have their zeros read (as the compiled loop's)
_F64 = np.dtype("float64")


# --------------------------------------------------------------------------- which zeros a call has
def zero_masks(leaves, read=None) -> tuple:
    """For each leaf: None, or (shape, packed mask of its exact zeros) for a float64 leaf of at most SMALL
    elements that has a zero; ``read[i]`` False: leaf i's zeros are not read (a leaf that differs between the
    runs of a batch)."""
    out = []
    for i, leaf in enumerate(leaves):
        if (read is not None and not read[i]) or isinstance(leaf, jax.core.Tracer):
            out.append(None)
            continue
        dtype = leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype  # a device array: read if small
        if np.dtype(dtype) != _F64 or not 0 < np.size(leaf) <= SMALL:
            out.append(None)
            continue
        m = np.asarray(leaf) == 0.0
        out.append((m.shape, np.packbits(m.reshape(-1)).tobytes()) if m.any() else None)
    return tuple(out)


def _unpack(key):
    if key is None:
        return None
    shape, bits = key
    size = int(np.prod(shape, dtype=np.int64))
    return np.unpackbits(np.frombuffer(bits, np.uint8))[:size].astype(bool).reshape(shape)


def folded(fn, masks: tuple):
    """``fn`` (of pytrees of arrays) with the zeros ``masks`` known (:func:`zero_masks` of the leaves of its
    ``(args, kwargs)``): traced afresh at each call, inside the caller's jit and vmap, and evaluated by
    :func:`evaluate`."""
    unpacked = [_unpack(k) for k in masks]

    def run(*args, **kwargs):
        leaves, tree = jax.tree_util.tree_flatten((args, kwargs))
        if len(leaves) != len(unpacked):
            raise ValueError(f"{len(leaves)} arguments for {len(unpacked)} masks")

        def flat(*ls):
            a, kw = jax.tree_util.tree_unflatten(tree, ls)
            return fn(*a, **kw)

        closed, shape = jax.make_jaxpr(flat, return_shape=True)(*leaves)  # fn's own errors are raised here
        try:
            outs = evaluate(closed, leaves, unpacked)
        except Exception as exc:  # noqa: BLE001 -- a bug here must cost speed, not the run: the plain program runs
            log.warning("the loop runs without its known zeros left out (%s: %s)", type(exc).__name__, exc)
            return fn(*args, **kwargs)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shape), outs)

    return run


class Specialised:
    """A jitted function whose calls with concrete arguments run a program specialised on their zeros.

    ``fn(*args, **kwargs)`` as ``jax.jit(fn, static_argnames=...)``; ``skip``: positions and names of arguments
    whose zeros are not read (an initial state, zero at the start only). Called with traced arguments (inside
    another jit, vmap or grad), it is the plain jitted ``fn`` (``plain``). Up to PROGRAMS programs are kept.
    """

    def __init__(self, fn, static_argnames=(), skip=()):
        self.fn, self.static, self.skip = fn, tuple(static_argnames), frozenset(skip)
        self.plain = jax.jit(fn, static_argnames=self.static)
        functools.update_wrapper(self, fn)
        self._programs: dict = {}
        self._lock = threading.Lock()

    def key(self, *args, **kwargs):
        """What decides a call's compiled program: the static arguments (with their types, as jit tells 1 from 1.0),
        the structure, shapes and dtypes of the others and their zeros; None for traced arguments."""
        static = tuple(sorted((k, type(v), v) for k, v in kwargs.items() if k in self.static))
        dynamic = {k: v for k, v in kwargs.items() if k not in self.static}
        leaves, tree = jax.tree_util.tree_flatten((args, dynamic))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None
        read = [i not in self.skip for i, a in enumerate(args) for _ in jax.tree_util.tree_leaves(a)]
        read += [k not in self.skip for k in sorted(dynamic) for _ in jax.tree_util.tree_leaves(dynamic[k])]
        masks = zero_masks(leaves, read)
        return tree, static, masks, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__))) for x in leaves)

    def _program(self, args, kwargs):
        key = self.key(*args, **kwargs)
        dynamic = {k: v for k, v in kwargs.items() if k not in self.static}
        if key is None:
            return None, dynamic, None
        tree, static, masks, _ = key
        key = key[:3]  # jit tells shapes apart itself
        with self._lock:  # threads asking for one program share it (reproduce compiles on two)
            if key not in self._programs:
                if len(self._programs) >= PROGRAMS:
                    self._programs.pop(next(iter(self._programs)))  # the oldest: a sweep of zero patterns stays bounded
                fn = functools.partial(self.fn, **{k: v for k, _, v in static})
                self._programs[key] = jax.jit(folded(fn, masks))
            return self._programs[key], dynamic, key

    def _forget(self, key):
        with self._lock:  # a program whose trace failed is not kept: the next call traces again
            self._programs.pop(key, None)

    def __call__(self, *args, **kwargs):
        program, dynamic, key = self._program(args, kwargs)
        if program is None:
            return self.plain(*args, **kwargs)
        try:
            return program(*args, **dynamic)
        except Exception:
            self._forget(key)
            raise

    def lower(self, *args, **kwargs):
        """As ``jax.jit(fn).lower``; the compiled result is called with the arguments that are not static, and is
        the program for these arguments' zeros: call it with arguments that have the same zeros (or call this
        object, which picks the program for each call's zeros)."""
        program, dynamic, key = self._program(args, kwargs)
        if program is None:
            return self.plain.lower(*args, **kwargs)
        try:
            return program.lower(*args, **dynamic)
        except Exception:
            self._forget(key)
            raise


# --------------------------------------------------------------------------- evaluating a jaxpr with known zeros
# A value is (x, m): x the JAX value, or None where it is all zeros and was not computed; m None (no zero known)
# or a bool array of x's shape, True where the entry is an exact zero.

def evaluate(closed, args, masks):
    """The outputs of the ClosedJaxpr ``closed`` at ``args``, ``masks[i]`` (None or a bool array) the known exact
    zeros of ``args[i]`` (the jaxpr's constants' are read too)."""
    return _values(_eval(closed.jaxpr, _consts(closed), list(zip(args, masks))), closed.jaxpr.outvars)


def _consts(closed):
    return [(c, _mask_of(c)) for c in closed.consts]


def _mask_of(value):
    if isinstance(value, jax.core.Tracer):
        return None
    a = np.asarray(value)
    return a == 0.0 if a.dtype == _F64 else None


def _known(m) -> bool:
    return m is not None and bool(m.any())


def _all(m) -> bool:
    return m is not None and bool(m.all())


def _value(x, aval):
    return lax.full(aval.shape, 0.0, aval.dtype) if x is None else x


def _values(pairs, variables):
    """The arrays of the values (x, m) of these variables, known zeros made arrays of zeros."""
    return [_value(x, v.aval) for (x, _), v in zip(pairs, variables)]


def _eval(jaxpr, consts, args):
    """Evaluate one scope (a jaxpr), its values (x, m); the operands of a primitive that tells +0 from -0 (atan2's
    branch cut) are the plain program's, recomputed from the scope's inputs where a known zero changed them."""
    env, producer, altered, exact = {}, {}, set(), {}
    lit = lambda v: type(v).__name__ == "Literal"  # noqa: E731

    def read(v):
        return (v.val, _mask_of(v.val)) if lit(v) else env[v]

    def value(v):
        if lit(v):
            return v.val
        return exact[v] if v in exact else _value(env[v][0], v.aval)

    def plain(v):
        """v's value in the plain program: its producers evaluated again without known zeros (memoised)."""
        if lit(v):
            return v.val
        todo = [v]
        while todo:
            u = todo[-1]
            if u in exact or u not in altered or u not in producer:
                todo.pop()
                continue
            eqn = producer[u]
            missing = [w for w in eqn.invars if not lit(w) and w in altered and w in producer and w not in exact]
            if missing:
                todo.extend(missing)
                continue
            todo.pop()
            for w, o in zip(eqn.outvars, _bind_values(eqn, [value(w) for w in eqn.invars])):
                exact[w] = o
        return value(v)

    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    altered.update(v for v, (x, _) in zip(jaxpr.constvars + jaxpr.invars, consts + args) if x is None)
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        changed = any(not lit(v) and v in altered for v in eqn.invars)
        if changed and eqn.primitive.name in _SIGNED:  # the plain program's operands, so its very values
            outs, same, changed = [(o, None) for o in _bind_values(eqn, [plain(v) for v in eqn.invars])], True, False
        else:
            outs, same = _rule(eqn, ins)
        for v, o in zip(eqn.outvars, outs):
            if type(v).__name__ != "DropVar":
                env[v] = o
                producer[v] = eqn
                if changed or not same:
                    altered.add(v)
    return [read(v) for v in jaxpr.outvars]


def _bind_values(eqn, values):
    bound = eqn.primitive.get_bind_params(eqn.params)  # (subfuns, params) before JAX 0.7, params after
    subfuns, params = bound if isinstance(bound, tuple) else ((), bound)
    with eqn.ctx.manager:
        outs = eqn.primitive.bind(*subfuns, *values, **params)
    return list(outs) if eqn.primitive.multiple_results else [outs]


def _bind(eqn, ins):
    return _bind_values(eqn, _values(ins, eqn.invars))


def _computed(eqn, ins, mask=None):
    return [(o, mask) for o in _bind(eqn, ins)], True


def _dense(m, aval):
    return np.zeros(aval.shape, bool) if m is None else np.broadcast_to(m, aval.shape)


def _reshape(m, p):
    if p.get("dimensions") is not None:  # the operand's axes permuted first (a Fortran-order reshape)
        m = np.transpose(m, p["dimensions"])
    return np.reshape(m, p["new_sizes"])


# the zeros of a rearranged array: the same rearrangement of its mask
_MOVES = {
    "slice": lambda m, p: m[tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"],
                                                                     p["strides"] or (1,) * m.ndim))],
    "squeeze": lambda m, p: np.squeeze(m, tuple(p["dimensions"])),
    "reshape": _reshape,
    "broadcast_in_dim": lambda m, p: np.broadcast_to(
        np.reshape(m, [m.shape[p["broadcast_dimensions"].index(d)] if d in p["broadcast_dimensions"] else 1
                       for d in range(len(p["shape"]))]), p["shape"]),
    "transpose": lambda m, p: np.transpose(m, p["permutation"]),
    "convert_element_type": lambda m, p: m,
    "copy": lambda m, p: m,
    "copy_p": lambda m, p: m,
    "neg": lambda m, p: m,
    "abs": lambda m, p: m,
    "sqrt": lambda m, p: m,
    "integer_pow": lambda m, p: m if p["y"] > 0 else np.zeros_like(m),
}
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr"}  # inlined (differentiation is done: the jaxpr is what runs)
# not inlined: custom_vmap_call (elementary's tanh and erfinv branches, sosmc.model.ops.cond), which is bound again
# with its function folded and its batching rule as it was (:func:`_custom_vmap`)
# primitives whose result tells +0 from -0 in an operand: they get the plain program's operands
_SIGNED = {"atan2", "sign", "copysign", "nextafter"}


def _rule(eqn, ins):
    """(outputs, whether they are the plain program's values given these inputs) of one equation."""
    name = eqn.primitive.name
    masks = [m for _, m in ins]
    if not any(_known(m) for m in masks):
        return _computed(eqn, ins)
    if name in _CALLS:
        sub = eqn.params[_CALLS[name]]
        return _eval(sub.jaxpr, _consts(sub), ins), False
    if name == "scan":
        return _scan(eqn, ins), False
    if name == "cond":
        return _cond(eqn, ins), False
    if name == "custom_vmap_call":
        return _custom_vmap(eqn, ins), False
    if eqn.primitive.multiple_results:
        if name == "unstack" and eqn.invars[0].aval.dtype == _F64:
            m, axis = _dense(masks[0], eqn.invars[0].aval), eqn.params["axis"]
            parts = [np.take(m, i, axis=axis) for i in range(m.shape[axis])]
            outs = [None] * len(parts) if ins[0][0] is None else _bind(eqn, ins)
            return [(None if p.all() else o, p) for o, p in zip(outs, parts)], False
        return _computed(eqn, ins)
    out = eqn.outvars[0].aval
    if out.dtype != _F64:
        return _computed(eqn, ins)
    zero = [(None, np.ones(out.shape, bool))], False
    kept = lambda i: (ins[i] if eqn.invars[i].aval.shape == out.shape and eqn.invars[i].aval.dtype == _F64  # noqa: E731
                      else None)
    if name == "mul":
        m = _dense(masks[0], out) | _dense(masks[1], out)
    elif name in ("add", "add_any", "sub"):
        if _all(masks[0]) and _all(masks[1]):
            return zero
        if _all(masks[1]) and kept(0) is not None:
            return [kept(0)], False
        if _all(masks[0]) and kept(1) is not None:
            x, m = kept(1)
            return [(x if name != "sub" else lax.neg(x), m)], False
        m = _dense(masks[0], out) & _dense(masks[1], out)
    elif name == "div":
        m = _dense(masks[0], out)
    elif name in ("dot_general", "reduce_sum"):
        return zero if any(_all(m) for m in masks) else _computed(eqn, ins)
    elif name in _MOVES and eqn.invars[0].aval.dtype == _F64:
        m = np.array(_MOVES[name](_dense(masks[0], eqn.invars[0].aval), eqn.params), dtype=bool)
    elif name == "select_n":
        m = np.logical_and.reduce([_dense(c, out) for c in masks[1:]])
    elif name in ("concatenate", "stack"):
        parts = [_dense(c, v.aval) for c, v in zip(masks, eqn.invars)]
        m = (np.concatenate(parts, eqn.params["dimension"]) if name == "concatenate"
             else np.stack(parts, eqn.params["axis"]))
    else:
        return _computed(eqn, ins)
    return zero if m.all() else _computed(eqn, ins, m)


def _scan(eqn, ins):
    """A scan whose constants have known zeros: its body evaluated with them (the carry's are not tracked)."""
    p = eqn.params
    nc, nk = p["num_consts"], p["num_carry"]
    consts, carry0, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]
    if not any(_known(m) for _, m in consts):
        return _computed(eqn, ins)[0]
    body = p["jaxpr"]

    def step(carry, x):
        outs = _eval(body.jaxpr, _consts(body), consts + [(c, None) for c in carry] + [(a, None) for a in x])
        outs = _values(outs, body.jaxpr.outvars)
        return outs[:nk], outs[nk:]

    carry, ys = lax.scan(step, _values(carry0, eqn.invars[nc:nc + nk]), _values(xs, eqn.invars[nc + nk:]),
                         length=p["length"], reverse=p["reverse"], unroll=p.get("unroll", 1))
    return [(c, None) for c in carry] + [(y, None) for y in ys]


def _custom_vmap(eqn, ins):
    """A custom_vmap_call whose operands have known zeros: its function (what runs unbatched: a single run) evaluated
    with them; its batching rule, which traces its Python functions again, stays as it was (a batch folds nothing in
    it). Bound as it is where the folded function holds constants of its own."""
    call = eqn.params["call"]
    masks = [m for _, m in ins]

    def function(*vals):
        return _values(_eval(call.jaxpr, _consts(call), list(zip(vals, masks))), call.jaxpr.outvars)

    vals = _values(ins, eqn.invars)
    closed = jax.make_jaxpr(function)(*vals)
    if closed.consts:
        return _computed(eqn, ins)[0]
    return [(o, None) for o in _bind_values(eqn.replace(params=dict(eqn.params, call=closed)), vals)]


def _cond(eqn, ins):
    """A cond whose operands have known zeros (its index, an integer, has none): each branch evaluated with them."""
    index, ops = ins[0], ins[1:]

    def branch(b):
        def fn(*vals):
            return _values(_eval(b.jaxpr, _consts(b), [(v, m) for v, (_, m) in zip(vals, ops)]), b.jaxpr.outvars)
        return fn

    vals = _values(ops, eqn.invars[1:])
    return [(o, None) for o in lax.switch(index[0], [branch(b) for b in eqn.params["branches"]], *vals)]
