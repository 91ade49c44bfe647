"""C from a jaxpr: the body of the closed loop's ``scan`` as straight-line SIMD code over a tile of runs.

The loop body is traced once, for one run, by JAX (:mod:`sosmc.sim.loop`); this module turns that
jaxpr into one C function. Every array of the body is small (a state, a 6 x 6 matrix), so it is
scalarised: each element becomes one C variable and each operation one assignment, in static single
assignment form. Values that differ between runs ("varying": the state, a drawn uncertainty) are
GCC vectors of ``LANES`` doubles, one lane per run; values shared by the runs of a batch ("uniform":
the step index, the tabulated reference, the vehicle) are plain scalars. Reshapes, slices,
transposes and broadcasts emit no code: they only rearrange the element lists. Inner scans (the RK4
stages), ``jit`` and ``custom_jvp`` calls are inlined; a ``cond`` on an index the runs share (the step
number) becomes C ``if`` blocks, one on a per-run index evaluates its branches and selects.

The floating-point operations are the jaxpr's own, one for one and in its order, less those with a
zero known when the code is written (:func:`fold_zero`); sums over an axis (``reduce_sum``,
``dot_general``) add left to right. The result agrees with XLA's to rounding
(tests/test_native.py). A primitive this module does not know raises :class:`Unsupported`, and the
caller keeps the JAX loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

SMALL = 256  # operands of at most this many elements are read into variables once per tile
LIMIT = 4096  # the most elements an array may have to be scalarised (the tabulated reference is read, not copied)


class Unsupported(Exception):
    """The jaxpr uses something this generator cannot translate; the JAX loop runs instead."""


def kind_of(aval) -> str:
    """'f' (float64), 'i' (int32/int64), 'u' (uint32), 'U' (uint64) or 'b' (bool) for an abstract value; anything
    else (a PRNG key array, float32) is unsupported. Unsigned values live in 64-bit integers: a uint32 as its value
    in [0, 2^32), kept there by masking after every operation that could leave it; a uint64 as its bits."""
    dt = np.dtype(aval.dtype)
    if dt == np.float64:
        return "f"
    if dt in (np.int64, np.int32):
        return "i"
    if dt == np.uint32:
        return "u"
    if dt == np.uint64:
        return "U"
    if dt == np.bool_:
        return "b"
    raise Unsupported(f"dtype {dt} (the generator handles float64, int32/int64, uint32/uint64 and bool)")


def ctype(kind: str, vary: bool) -> str:
    return ("vd" if kind == "f" else "vi") if vary else ("double" if kind == "f" else "long long")


def literal(value, kind: str) -> str:
    """A C literal for a scalar of this kind (bools as 0/1)."""
    if kind == "b":
        return "1" if bool(value) else "0"
    if kind == "i":
        return f"{int(value)}LL"
    if kind in "uU":  # the bits, as a signed 64-bit literal
        v = int(value) % 2**64
        v = v - 2**64 if v >= 2**63 else v
        return "(-9223372036854775807LL - 1)" if v == -2**63 else (f"({v}LL)" if v < 0 else f"{v}LL")
    v = float(value)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    s = repr(v)
    return f"({s})" if s.startswith("-") else s


@dataclass
class Val:
    """One array of the trace: its shape, kind, whether it varies between runs, and its elements.

    ``el``: an object array (of ``shape``) of C expressions, one per element; or None for a large array
    read in place from memory at ``mem`` (row-major; varying ones store the lanes of an element together).
    ``known``: the values, where they are fixed when the code is generated (literals, constants, iota).
    """

    shape: tuple
    kind: str
    vary: bool
    el: np.ndarray | None = None
    mem: str | None = None
    known: np.ndarray | None = None
    local: bool = False  # ``mem`` is a local C array of this value's own type (not a strided input buffer)

    def __post_init__(self):
        if self.el is not None and not (isinstance(self.el, np.ndarray) and self.el.dtype == object):
            el = np.empty((), dtype=object) if isinstance(self.el, str) else None
            if el is not None:
                el[()] = self.el
                self.el = el
            else:
                self.el = np.array(self.el, dtype=object)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def elements(self) -> np.ndarray:
        if self.el is not None:
            return self.el
        if self.size > LIMIT:
            raise Unsupported(f"an array of {self.size} elements used element by element")
        return np.array([self.load(str(i)) for i in range(self.size)], dtype=object).reshape(self.shape)

    def load(self, offset: str) -> str:
        if self.local or not self.vary:
            return f"{self.mem}[{offset}]"
        return f"LD{'V' if self.kind == 'f' else 'I'}({self.mem} + ({offset}) * LANES)"


def const_val(value) -> Val:
    """A value fixed at generation time (a literal or a closed-over constant of the jaxpr)."""
    a = np.asarray(value)
    k = kind_of(a)
    if a.size > LIMIT:
        raise Unsupported(f"a constant of {a.size} elements")
    el = np.array([ZERO[False] if k == "f" and v == 0.0 and not np.signbit(v) else literal(v, k) for v in a.ravel()],
                  dtype=object).reshape(a.shape)
    return Val(tuple(a.shape), k, False, el, known=a.copy())


def widen(expr: str, kind: str) -> str:
    """A uniform expression as a varying one (bools become lane masks -1/0)."""
    if kind == "f":
        return ZERO[True] if isinstance(expr, Zero) else f"BD({expr})"
    return f"BI(-({expr}))" if kind == "b" else f"BI({expr})"


def as_vary(v: Val, vary: bool) -> np.ndarray:
    """The elements of ``v``, widened to varying when ``vary`` and v is uniform."""
    el = v.elements()
    if vary and not v.vary:
        out = np.empty(el.shape, dtype=object)
        for idx in np.ndindex(*el.shape):
            out[idx] = widen(el[idx], v.kind)
        return out
    return el


class Zero(str):
    """An element known to be exactly +0 when the code is generated: a literal or constant zero of the
    jaxpr, or an entry of a shared operand the kernel is specialised on (:func:`scan_program`). The
    operations of :func:`fold_zero` on it emit no code."""


ZERO = {False: Zero("0.0"), True: Zero("BD(0.0)")}  # uniform and varying


def fold_zero(p: str, a: str, b: str | None, vary: bool) -> str | None:
    """The float operation ``p`` on elements a, b where one is a :class:`Zero`, without code; else None.

    x * 0 -> 0, x + 0 -> x, x - 0 -> x, 0 - x -> -x, -0 -> 0: IEEE arithmetic for every finite x, up to
    the sign of a zero result. A NaN or infinite x times such a zero is 0 here, where XLA gives NaN; a run
    whose state is not finite has diverged, and its state still says so. Folding cascades: a product
    with a zero is a zero for the next operation, so whole expressions that only feed zero products go.
    """
    za, zb = isinstance(a, Zero), isinstance(b, Zero)
    if p == "mul" and (za or zb):
        return ZERO[vary]
    if p in ("add", "add_any") and (za or zb):
        return b if za else a
    if p == "sub" and zb:
        return a
    if p == "sub" and za:
        return f"(-{b})"
    if p == "neg" and za:
        return ZERO[vary]
    return None


# --------------------------------------------------------------------------- elementwise operations
UNARY_F = {  # primitive -> C function on one double (its lane-wise vector version is "v_" + name)
    "floor": "floor", "ceil": "ceil", "sqrt": "sqrt", "exp": "exp", "log": "log", "log1p": "log1p",
    "expm1": "expm1", "tanh": "tanh", "sin": "sin", "cos": "cos", "tan": "tan", "atan": "atan", "asin": "asin",
    "acos": "acos", "sinh": "sinh", "cosh": "cosh", "cbrt": "cbrt", "exp2": "exp2", "erf": "erf",
    "abs": "fabs", "sign": "sgn", "rsqrt": "rsqrt", "logistic": "logistic", "is_finite": None,
}
BINARY_F = {"pow": "pow", "atan2": "atan2", "nextafter": "nextafter", "rem": "fmod", "max": "maxd", "min": "mind"}
INFIX = {"add": "+", "add_any": "+", "sub": "-", "mul": "*", "div": "/", "and": "&", "or": "|", "xor": "^",
         "eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">=", "shift_left": "<<",
         "shift_right_arithmetic": ">>"}
TOTAL_ORDER = {"lt_to": "<", "le_to": "<=", "eq_to": "=="}
FOLD = {  # integer and bool operations evaluated at generation time when their inputs are known
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "and": np.bitwise_and, "or": np.bitwise_or,
    "eq": np.equal, "ne": np.not_equal, "lt": np.less, "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal,
    "max": np.maximum, "min": np.minimum, "neg": np.negative, "xor": np.bitwise_xor,
    "shift_left": lambda a, b: _shift(np.left_shift, a, b), "shift_right_logical": lambda a, b: _shift(np.right_shift, a, b),
}


def _shift(op, a, b):
    """XLA's shifts: by the type's width or more gives 0 (NumPy's and C's are undefined there); a logical right
    shift of a signed value shifts its bits as unsigned."""
    a, b = np.asarray(a), np.asarray(b)
    width = 8 * a.dtype.itemsize
    bits = a.view(np.dtype(f"u{a.dtype.itemsize}")) if op is np.right_shift and a.dtype.kind == "i" else a
    safe = np.where((b >= 0) & (b < width), b, 0).astype(bits.dtype)
    return np.where((b >= 0) & (b < width), op(bits, safe), 0).astype(bits.dtype).view(a.dtype)


M32 = "0xffffffffLL"


class Emitter:
    """Collects the C statements of one function body; every value is a fresh ``const`` temporary."""

    def __init__(self):
        self.lines: list[str] = []
        self.count = 0

    def tmp(self, kind: str, vary: bool, expr: str) -> str:
        name = f"t{self.count}"
        self.count += 1
        self.lines.append(f"const {ctype(kind, vary)} {name} = {expr};")
        return name

    def fresh(self, prefix: str = "a") -> str:
        self.count += 1
        return f"{prefix}{self.count}"

    # ---- one operation on scalars (C expressions of the given kinds), returning an expression
    def scalar_op(self, prim: str, args: list[str], kinds: list[str], vary: bool, out_kind: str, params: dict) -> str:
        k0 = kinds[0] if kinds else out_kind
        if k0 in "uU" and prim != "convert_element_type" and prim != "bitcast_convert_type" and prim != "select_n":
            return self.unsigned_op(prim, args, k0, vary)
        if prim in TOTAL_ORDER:  # float64 in IEEE total order (-NaN < -inf < -0 < +0 < inf < NaN): as ordered ints
            a, b = (f"{'v' if vary else 's'}_tokey({x})" for x in args) if k0 == "f" else args
            return f"({a} {TOTAL_ORDER[prim]} {b})"
        if prim in INFIX:
            if prim in ("shift_left", "shift_right_arithmetic") and out_kind != "i":
                raise Unsupported(prim)
            return f"({args[0]} {INFIX[prim]} {args[1]})"  # a comparison: 0/1 shared, a -1/0 mask varying
        if prim == "neg":
            return f"(-{args[0]})"
        if prim == "not":
            if k0 == "b":
                return f"(~{args[0]})" if vary else f"(!{args[0]})"
            return f"(~{args[0]})"
        if prim == "integer_pow":
            return self.integer_pow(args[0], params["y"], out_kind, vary)
        if prim == "square":
            return f"({args[0]} * {args[0]})"
        if prim == "round":
            fn = "round" if int(params.get("rounding_method", 0)) == 0 else "rint"
            return f"v_{fn}({args[0]})" if vary else f"{fn}({args[0]})"
        if prim == "is_finite":
            return f"(({args[0]} - {args[0]}) == 0.0)" if vary else f"((long long)isfinite({args[0]}))"
        if prim in UNARY_F and k0 == "f":
            fn = UNARY_F[prim]
            return f"v_{fn}({args[0]})" if vary else f"{fn}({args[0]})"
        if prim == "abs" and k0 == "i":
            return f"vabsi({args[0]})" if vary else f"llabs({args[0]})"
        if prim in ("max", "min"):
            fn = prim + ("d" if k0 == "f" else "i")
            return f"v_{fn}({args[0]}, {args[1]})" if vary else f"s_{fn}({args[0]}, {args[1]})"
        if prim in BINARY_F and k0 == "f":
            fn = BINARY_F[prim]
            return f"v_{fn}({args[0]}, {args[1]})" if vary else f"{fn}({args[0]}, {args[1]})"
        if prim == "rem" and k0 == "i":
            return f"({args[0]} % {args[1]})"
        if prim == "clamp":  # clamp(lo, x, hi) = min(max(x, lo), hi)
            sfx = "d" if kinds[1] == "f" else "i"
            pre = "v_" if vary else "s_"
            return f"{pre}min{sfx}({pre}max{sfx}({args[1]}, {args[0]}), {args[2]})"
        if prim == "convert_element_type":
            return self.convert(args[0], k0, out_kind, vary, 8 * np.dtype(params.get("new_dtype", np.int64)).itemsize)
        if prim == "bitcast_convert_type":
            if {k0, out_kind} not in ({"f", "i"}, {"f", "U"}):
                raise Unsupported("bitcast_convert_type other than float64 <-> int64/uint64")
            if vary:
                return f"((vi){args[0]})" if out_kind != "f" else f"((vd){args[0]})"
            return f"d2i({args[0]})" if out_kind != "f" else f"i2d({args[0]})"
        raise Unsupported(f"primitive '{prim}'")

    def unsigned_op(self, prim: str, args: list[str], kind: str, vary: bool) -> str:
        """An operation on uint32 ('u', kept in [0, 2^32) by a mask) or uint64 ('U') values held in 64-bit ints; the
        arithmetic runs on unsigned types, where C defines wrap-around. Shift amounts are known (:meth:`shift`)."""
        mask = (lambda e: f"({e} & {M32})") if kind == "u" else (lambda e: e)
        uns = (lambda e: f"((vu)({e}))") if vary else (lambda e: f"((unsigned long long)({e}))")
        sig = (lambda e: f"((vi)({e}))") if vary else (lambda e: f"((long long)({e}))")
        if prim in ("and", "or", "xor"):
            return f"({args[0]} {INFIX[prim]} {args[1]})"
        if prim in ("add", "sub", "mul"):
            return mask(sig(f"{uns(args[0])} {INFIX[prim]} {uns(args[1])}"))
        if prim in ("div", "rem"):  # C's unsigned quotient and remainder are XLA's (a zero divisor aside)
            return sig(f"{uns(args[0])} {'/' if prim == 'div' else '%'} {uns(args[1])}")
        if prim == "not":
            return mask(f"(~{args[0]})")
        if prim == "neg":
            return mask(sig(f"-{uns(args[0])}"))
        if prim in ("shift_left", "shift_right_logical"):
            op = "<<" if prim == "shift_left" else ">>"
            return mask(sig(f"{uns(args[0])} {op} {args[1]}"))
        if kind == "u" and prim in ("eq", "ne", "lt", "le", "gt", "ge"):  # values in [0, 2^32): signed order is theirs
            return f"({args[0]} {INFIX[prim]} {args[1]})"
        if kind == "u" and prim in ("max", "min"):
            return f"v_{prim}i({args[0]}, {args[1]})" if vary else f"s_{prim}i({args[0]}, {args[1]})"
        raise Unsupported(f"primitive '{prim}' on {'uint32' if kind == 'u' else 'uint64'}")

    def integer_pow(self, x: str, y: int, kind: str, vary: bool) -> str:
        """x**y by binary powering, as JAX lowers ``integer_pow``."""
        recip, y = y < 0, abs(int(y))
        if y == 0:
            one = literal(1, kind)
            return widen(one, kind) if vary else one
        acc = None
        base = x
        while y > 0:
            if y & 1:
                acc = base if acc is None else self.tmp(kind, vary, f"({acc} * {base})")
            y >>= 1
            if y > 0:
                base = self.tmp(kind, vary, f"({base} * {base})")
        return f"(1.0 / {acc})" if recip else acc

    def convert(self, x: str, src: str, dst: str, vary: bool, bits: int = 64) -> str:
        """``bits``: the width of an integer target (a float converts to it saturating, NaN to 0, as XLA's does)."""
        if src == dst:
            return x
        if "u" in (src, dst) or "U" in (src, dst):
            return self.convert_unsigned(x, src, dst, vary, bits)
        if src == "f" and dst == "i":
            return f"{'v' if vary else 's'}_f2i{32 if bits <= 32 else 64}({x})"
        if vary:
            if dst == "b":
                return f"({x} != {'0.0' if src == 'f' else '0'})"
            if src == "b":  # mask -1/0 -> 1/0
                return "__builtin_convertvector(-(" + x + "), vd)" if dst == "f" else f"(-({x}))"
            return f"__builtin_convertvector({x}, {'vd' if dst == 'f' else 'vi'})"
        if dst == "b":
            return f"((long long)({x} != 0))"
        return f"((double)({x}))" if dst == "f" else f"((long long)({x}))"

    def convert_unsigned(self, x: str, src: str, dst: str, vary: bool, bits: int = 64) -> str:
        """Conversions to and from the unsigned kinds: modulo 2^32 into uint32 and int32 (sign-extended), bits kept
        between 64-bit ints."""
        if src == "b":
            x, src = self.convert(x, "b", "i", vary), "i"
        if dst == "b":
            return self.convert(x, "i", "b", vary)
        if dst == "u":
            if src == "f":
                raise Unsupported("convert_element_type from float64 to uint32")
            return x if src == "u" else f"({x} & {M32})"
        if dst == "U":
            if src == "f":
                raise Unsupported("convert_element_type from float64 to uint64")
            return x
        if dst == "f" and src == "u":  # in [0, 2^32): the signed conversion is exact
            return self.convert(x, "i", "f", vary)
        if dst == "i":
            return f"(((({x}) & {M32}) ^ 0x80000000LL) - 0x80000000LL)" if bits <= 32 else x
        raise Unsupported("convert_element_type from uint64 to float64")

    def select(self, pred: str, pred_kind: str, pred_vary: bool, cases: list[str], case_kind: str) -> str:
        """select_n(pred, *cases): cases[pred] (a bool pred picks cases[1] when true)."""
        if not pred_vary:
            e = cases[-1]
            for i in range(len(cases) - 2, -1, -1):
                cond = f"!{pred}" if (pred_kind == "b" and i == 0) else f"{pred} == {i}"
                e = f"(({cond}) ? {cases[i]} : {e})"
            return e
        blend = "vseld" if case_kind == "f" else "vseli"
        if pred_kind == "b":
            return f"{blend}({pred}, {cases[1]}, {cases[0]})"
        e = cases[-1]
        for i in range(len(cases) - 2, -1, -1):
            e = f"{blend}(({pred} == {i}), {cases[i]}, {e})"
        return e


@dataclass
class Program:
    """The generated kernel: its C source and how its inputs and outputs are laid out."""

    source: str
    in_vary: list[bool]
    in_kinds: list[str]
    in_shapes: list[tuple]
    out_vary: list[bool]
    out_kinds: list[str]
    out_shapes: list[tuple]
    lanes: int
    stats: dict = field(default_factory=dict)

# --------------------------------------------------------------------------- walking a jaxpr
SUBJAXPR = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
            "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr",
            "checkpoint": "jaxpr", "remat": "jaxpr", "custom_vmap_call": "call"}
ELEMENTWISE = (set(INFIX) | set(UNARY_F) | set(BINARY_F)
               | {"neg", "not", "integer_pow", "square", "round", "convert_element_type", "bitcast_convert_type",
                  "clamp", "shift_right_logical"} | set(TOTAL_ORDER))
RANDOM = ("random_fold_in", "random_bits")  # on one key: its implementation's own jaxpr is translated
REDUCE = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_and": "and", "reduce_or": "or",
          "reduce_prod": "mul"}
UNROLL = 8  # inner scans up to this length are unrolled (the RK4 stages); longer ones become C loops
MAX_LINES = 400_000


def rare(branch) -> bool:
    """Whether a cond's branch (a closed jaxpr) was traced from a function named ``rare_*``: the model's hint that
    runs seldom take it (elementary.rare_tanh_each). A hint only: the C is correct either way."""
    info = getattr(branch.jaxpr, "debug_info", None)
    return (getattr(info, "func_name", None) or "").lstrip("_").startswith("rare_")


def _is_literal(v) -> bool:
    return type(v).__name__ == "Literal"


def vary_of(jaxpr, flags) -> list[bool]:
    """Which outputs of ``jaxpr`` may differ between runs, given which inputs do (any varying input taints)."""
    env = dict(zip(jaxpr.invars, flags))
    for e in jaxpr.eqns:
        f = any(env.get(v, False) for v in e.invars if not _is_literal(v))
        for o in e.outvars:
            env[o] = f
    return [False if _is_literal(v) else env.get(v, False) for v in jaxpr.outvars]


def _mask_if_bool(v, how: str, expr: str) -> str:
    """A shared bool is 0/1, a per-run one a lane mask -1/0: lanes loaded from a shared bool table become masks."""
    return f"(-({expr}))" if v.kind == "b" and how == "U" else expr


def _strides(shape) -> list[int]:
    out, acc = [], 1
    for d in reversed(shape):
        out.append(acc)
        acc *= d
    return out[::-1]


class Translator:
    """Emits the C of a jaxpr's equations into an :class:`Emitter`, value by value."""

    def __init__(self, em: Emitter):
        self.em = em
        self.zero_one: set[str] = set()  # per-run int temporaries known to hold 0 or 1 (bools converted)

    # ---- jaxprs
    def run(self, jaxpr, consts: list[Val], args: list[Val]) -> list[Val]:
        env = {}

        def read(v):
            return const_val(np.asarray(v.val, dtype=v.aval.dtype)) if _is_literal(v) else env[v]

        env.update(zip(jaxpr.constvars, consts))
        env.update(zip(jaxpr.invars, args))
        for eqn in jaxpr.eqns:
            outs = self.eqn(eqn, [read(v) for v in eqn.invars])
            for v, o in zip(eqn.outvars, outs):
                if type(v).__name__ != "DropVar":
                    env[v] = o
            if len(self.em.lines) > MAX_LINES:
                raise Unsupported(f"the loop body exceeds {MAX_LINES} C statements")
        return [read(v) for v in jaxpr.outvars]

    def closed(self, cj, args: list[Val]) -> list[Val]:
        return self.run(cj.jaxpr, [self.constant(c) for c in cj.consts], args)

    def constant(self, c) -> Val:
        a = np.asarray(c)
        if a.size <= LIMIT:
            return const_val(a)
        k = kind_of(a)
        name = self.em.fresh("k")
        data = ", ".join(literal(v, k) for v in a.ravel())
        self.em.lines.append(f"static const {ctype(k, False)} {name}[{a.size}] = {{{data}}};")
        return Val(tuple(a.shape), k, False, mem=name)

    # ---- one equation
    def eqn(self, e, ins: list[Val]) -> list[Val]:
        p, params = e.primitive.name, e.params
        avals = [v.aval for v in e.outvars]
        if p in SUBJAXPR:
            sub = params[SUBJAXPR[p]]
            return self.closed(sub, ins) if hasattr(sub, "consts") else self.run(sub, [], ins)
        if p == "scan":
            return self.scan(ins, params)
        if p == "cond":
            return self.cond(ins, params, avals)
        if p in ("copy", "copy_p", "optimization_barrier"):
            return list(ins)
        if p in ("random_wrap", "random_unwrap"):  # a key is its raw data here (uint32 words)
            return list(ins)
        if p in RANDOM:
            return self.random(e, ins)
        if p == "select_n":
            return [self.select_n(ins, avals[0])]
        if p in ELEMENTWISE:
            return [self.elementwise(p, ins, avals[0], params)]
        if p in REDUCE:
            return [self.reduce(REDUCE[p], ins[0], params["axes"], avals[0])]
        method = getattr(self, "op_" + p.replace("-", "_"), None)
        if method is None:
            raise Unsupported(f"primitive '{p}'")
        out = method(ins, params, avals)
        return out if isinstance(out, list) else [out]

    def random(self, e, ins: list[Val]) -> list[Val]:
        """``random_fold_in`` or ``random_bits`` on one key: the jaxpr of the key's implementation (threefry2x32:
        :meth:`op_threefry2x32`) applied to its raw data. Arrays of keys (``random_split``) are not translated."""
        import jax

        impl = getattr(e.invars[0].aval.dtype, "_impl", None)
        if impl is None or e.invars[0].aval.shape != () or ins[0].shape != tuple(impl.key_shape):
            raise Unsupported(f"'{e.primitive.name}' on anything but one key")
        data = [jax.ShapeDtypeStruct(tuple(impl.key_shape), np.uint32)]
        p = e.params
        if e.primitive.name == "random_fold_in":
            fn, data = impl.fold_in, data + [jax.ShapeDtypeStruct((), np.uint32)]
        else:
            fn = lambda k: impl.random_bits(k, p["bit_width"], tuple(p["shape"]))  # noqa: E731
        return self.closed(jax.make_jaxpr(fn)(*data), ins)

    def op_threefry2x32(self, ins, params, avals):
        """The Threefry-2x32 block cipher (20 rounds; Salmon et al. 2011, as JAX's ``threefry2x32``): keys k0, k1 and
        counts x0, x1, broadcast elementwise, to two words (``tf2x32`` of the prelude)."""
        shape = tuple(avals[0].shape)
        vary = any(v.vary for v in ins)
        els = [np.broadcast_to(as_vary(v, vary), shape) for v in ins]
        outs = [np.empty(shape, dtype=object), np.empty(shape, dtype=object)]
        for idx in np.ndindex(*shape):
            y0, y1 = self.em.fresh("y"), self.em.fresh("y")
            self.em.lines.append(f"{ctype('u', vary)} {y0}, {y1}; tf2x32{'v' if vary else 's'}("
                                 + ", ".join(el[idx] for el in els) + f", &{y0}, &{y1});")
            outs[0][idx], outs[1][idx] = y0, y1
        return [Val(shape, "u", vary, o) for o in outs]

    def op_iota_2x32_shape(self, ins, params, avals):
        """The high and low words of each element's row-major index (threefry's counters)."""
        shape = tuple(params["shape"])
        n = np.arange(int(np.prod(shape, dtype=np.int64)), dtype=np.uint64).reshape(shape)
        return [const_val((n >> np.uint64(32)).astype(np.uint32)), const_val((n & np.uint64(0xFFFFFFFF)).astype(np.uint32))]

    # ---- elementwise
    def elementwise(self, p: str, ins: list[Val], aval, params) -> Val:
        out_kind, shape = kind_of(aval), tuple(aval.shape)
        kinds = [v.kind for v in ins]
        if p == "convert_element_type" and out_kind == ins[0].kind:
            return ins[0]
        if p in ("div", "rem") and out_kind in "uU" and (ins[1].known is None or (ins[1].known == 0).any()):
            raise Unsupported(f"{p} of unsigned values by a divisor that may be 0 (C traps where XLA gives a value)")
        if p.startswith("shift_") and out_kind in "uU":  # C's shifts by the width or more are undefined
            amount = ins[1].known
            if amount is None or (amount < 0).any() or (amount >= 64).any():
                raise Unsupported(f"{p} of an unsigned value by an amount not in [0, 64) when the code is written")
        if all(v.known is not None for v in ins) and out_kind in "ibuU" and all(k in "ibuU" for k in kinds):
            if p in FOLD:
                return const_val(FOLD[p](*[v.known for v in ins]).astype(aval.dtype))
            if p == "convert_element_type":
                return const_val(ins[0].known.astype(aval.dtype))
            if p == "not":
                return const_val(~ins[0].known)
        vary = any(v.vary for v in ins)
        els = [np.broadcast_to(as_vary(v, vary), shape) for v in ins]
        out = np.empty(shape, dtype=object)
        foldable = p in ("mul", "add", "add_any", "sub", "neg")
        for idx in np.ndindex(*shape):
            args = [el[idx] for el in els]
            folded = fold_zero(p, args[0], args[1] if len(args) > 1 else None, vary) if foldable else None
            if folded is not None:
                out[idx] = folded
                continue
            out[idx] = self.em.tmp(out_kind, vary, self.em.scalar_op(p, args, kinds, vary, out_kind, params))
        if p == "convert_element_type" and kinds[0] == "b" and vary:  # lax.cond's index: its predicate as 0/1
            self.zero_one.update(out.ravel())
        return Val(shape, out_kind, vary, out)

    def select_n(self, ins: list[Val], aval) -> Val:
        pred, cases = ins[0], ins[1:]
        shape, kind = tuple(aval.shape), kind_of(aval)
        vary = any(v.vary for v in ins)
        ces = [np.broadcast_to(as_vary(c, vary), shape) for c in cases]
        if pred.known is not None:
            which = np.broadcast_to(pred.known.astype(np.int64), shape)
            out = np.empty(shape, dtype=object)
            for idx in np.ndindex(*shape):
                out[idx] = ces[int(which[idx])][idx]
            known = None
            if all(c.known is not None for c in cases):
                known = np.choose(which, [np.broadcast_to(c.known, shape) for c in cases])
            return Val(shape, kind, vary, out, known=known)
        pe = np.broadcast_to(pred.elements(), shape)
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(*shape):
            expr = self.em.select(pe[idx], pred.kind, pred.vary, [c[idx] for c in ces], kind)
            out[idx] = self.em.tmp(kind, vary, expr)
        return Val(shape, kind, vary, out)

    def reduce(self, op: str, v: Val, axes, aval) -> Val:
        axes = tuple(axes)
        el = v.elements()
        moved = np.moveaxis(el, axes, tuple(range(el.ndim - len(axes), el.ndim)))
        shape = tuple(aval.shape)
        groups = moved.reshape(shape + (-1,))
        out = np.empty(shape, dtype=object)
        for idx in np.ndindex(*shape):
            g = groups[idx]
            if g.size == 0:
                raise Unsupported("a reduction over an empty axis")
            acc = g[0]
            for x in g[1:]:
                folded = fold_zero(op, acc, x, v.vary) if op == "add" else None
                acc = folded if folded is not None else self.em.tmp(
                    v.kind, v.vary, self.em.scalar_op(op, [acc, x], [v.kind] * 2, v.vary, v.kind, {}))
            out[idx] = acc
        return Val(shape, v.kind, v.vary, out)

    # ---- rearrangements: no code, the element lists move
    def _restructure(self, v: Val, fn) -> Val:
        el = Val((), v.kind, v.vary, fn(v.elements())).el  # (a 0-d result comes back as one string)
        known = None if v.known is None else np.asarray(fn(v.known))
        return Val(tuple(el.shape), v.kind, v.vary, el, known=known)

    def _flat(self, v: Val, shape) -> Val:
        if v.el is None:  # a large array in memory keeps its row-major layout
            return Val(tuple(shape), v.kind, v.vary, mem=v.mem, local=v.local)
        return self._restructure(v, lambda a: a.reshape(shape))

    def op_squeeze(self, ins, params, avals):
        return self._flat(ins[0], avals[0].shape)

    def op_reshape(self, ins, params, avals):
        if params.get("dimensions") is not None:
            raise Unsupported("reshape with dimensions")
        return self._flat(ins[0], avals[0].shape)

    def op_broadcast_in_dim(self, ins, params, avals):
        shape, dims = tuple(params["shape"]), tuple(params["broadcast_dimensions"])
        if list(dims) != sorted(dims):
            raise Unsupported("broadcast_in_dim with permuted dimensions")
        full = [1] * len(shape)
        for j, d in enumerate(dims):
            full[d] = ins[0].shape[j]
        return self._restructure(ins[0], lambda a: np.broadcast_to(a.reshape(full), shape))

    def op_slice(self, ins, params, avals):
        strides = params.get("strides") or (1,) * len(params["start_indices"])
        sl = tuple(slice(s, e, st) for s, e, st in zip(params["start_indices"], params["limit_indices"], strides))
        return self._restructure(ins[0], lambda a: a[sl])

    def op_transpose(self, ins, params, avals):
        return self._restructure(ins[0], lambda a: a.transpose(params["permutation"]))

    def op_rev(self, ins, params, avals):
        return self._restructure(ins[0], lambda a: np.flip(a, tuple(params["dimensions"])))

    def _join(self, ins, fn, aval) -> Val:
        vary = any(v.vary for v in ins)
        el = fn([as_vary(v, vary) for v in ins])
        known = fn([v.known for v in ins]) if all(v.known is not None for v in ins) else None
        return Val(tuple(aval.shape), kind_of(aval), vary, el.reshape(aval.shape), known=known)

    def op_concatenate(self, ins, params, avals):
        return self._join(ins, lambda xs: np.concatenate(xs, params["dimension"]), avals[0])

    def op_stack(self, ins, params, avals):
        return self._join(ins, lambda xs: np.stack(xs, params["axis"]), avals[0])

    def op_split(self, ins, params, avals):
        cuts = np.cumsum(params["sizes"])[:-1]
        parts = np.split(np.arange(ins[0].shape[params["axis"]]), cuts)
        return [self._restructure(ins[0], lambda a, ix=ix: np.take(a, ix, axis=params["axis"])) for ix in parts]

    def op_unstack(self, ins, params, avals):
        ax = params["axis"]
        return [self._restructure(ins[0], lambda a, i=i: np.take(a, i, axis=ax)) for i in range(ins[0].shape[ax])]

    def op_pad(self, ins, params, avals):
        v, pv = ins
        cfg = params["padding_config"]
        if any(lo < 0 or hi < 0 or mid != 0 for lo, hi, mid in cfg):
            raise Unsupported("pad with negative or interior padding")
        vary = v.vary or pv.vary
        fill = as_vary(pv, vary).reshape(())[()]
        el = np.pad(as_vary(v, vary), [(lo, hi) for lo, hi, _ in cfg], constant_values=None)
        el[el == None] = fill
        return Val(tuple(avals[0].shape), v.kind, vary, el)

    def op_iota(self, ins, params, avals):
        shape, dim = tuple(params["shape"]), params["dimension"]
        a = np.arange(shape[dim]).reshape([-1 if i == dim else 1 for i in range(len(shape))])
        return const_val(np.broadcast_to(a, shape).astype(params["dtype"]))

    # ---- indexing with the step number and other run-independent indices
    def _base(self, v: Val) -> tuple[str, bool]:
        """A name to index v's elements at run time: its memory, or a local array built from its elements."""
        if v.el is None:
            return v.mem, True
        name = self.em.fresh("m")
        el = v.elements().ravel()
        self.em.lines.append(f"const {ctype(v.kind, v.vary)} {name}[{max(1, el.size)}] = {{{', '.join(el)}}};")
        return name, False

    def _read(self, v: Val, base: str, in_memory: bool, offset: str) -> str:
        return v.load(offset) if in_memory else f"{base}[{offset}]"

    def _index(self, s: Val, hi: int) -> str | int:
        """One start index, clamped into [0, hi] as XLA clamps them: an int if known, else a C temporary."""
        if s.vary:
            raise Unsupported("an index that differs between runs")
        if s.known is not None:
            return int(np.clip(int(s.known), 0, hi))
        e = s.elements().reshape(())[()]
        return self.em.tmp("i", False, f"s_mini(s_maxi((long long)({e}), 0LL), {hi}LL)")

    def op_dynamic_slice(self, ins, params, avals):
        v, starts, sizes = ins[0], ins[1:], params["slice_sizes"]
        if any(s.vary for s in starts):
            return self._slice_per_run(v, starts, sizes)
        st = [self._index(s, d - n) for s, d, n in zip(starts, v.shape, sizes)]
        if all(isinstance(x, int) for x in st):
            sl = tuple(slice(a, a + n) for a, n in zip(st, sizes))
            if v.el is None and v.size > LIMIT:
                return self._gather_static(v, [np.arange(a, a + n) for a, n in zip(st, sizes)], avals[0])
            return self._restructure(v, lambda a: a[sl])
        strides = _strides(v.shape)
        off = self.em.tmp("i", False, " + ".join(f"({x}) * {s}LL" for x, s in zip(st, strides)))
        base, mem = self._base(v)
        out = np.empty(tuple(sizes), dtype=object)
        for idx in np.ndindex(*sizes):
            c = sum(i * s for i, s in zip(idx, strides))
            out[idx] = self.em.tmp(v.kind, v.vary, self._read(v, base, mem, f"{off} + {c}"))
        return Val(tuple(sizes), v.kind, v.vary, out)

    def _per_run_base(self, v: Val) -> tuple[str, str]:
        """Where per-lane loads (``GATHER*``) read v: its name and how it is laid out (M, L or U)."""
        if v.el is None:
            return v.mem, ("L" if v.local else "M") if v.vary else "U"
        return self._base(v)[0], "L" if v.vary else "U"

    def _offset_per_run(self, starts) -> str:
        """sum of clamp(index, 0, hi) * stride over (index, hi, stride): a varying int, XLA's clamping of starts."""
        terms = [f"v_mini(v_maxi((vi)({e}), BI(0LL)), BI({hi}LL)) * {st}LL" for e, hi, st in starts]
        return self.em.tmp("i", True, " + ".join(terms) if terms else "BI(0LL)")

    def _load_per_run(self, v: Val, where: tuple[str, str], off: str, static: int) -> str:
        """Element ``off + static`` of v, a varying value: each lane its own (``GATHER*`` of the prelude)."""
        base, how = where
        expr = f"GATHER{how}{'D' if v.kind == 'f' else 'I'}({base}, {off} + {static}LL)"
        return self.em.tmp(v.kind, True, _mask_if_bool(v, how, expr))

    def _slice_per_run(self, v: Val, starts: list[Val], sizes) -> Val:
        """A dynamic slice at start indices that differ between runs, each clamped into range as XLA clamps them."""
        strides = _strides(v.shape)
        off = self._offset_per_run([(as_vary(s, True).reshape(())[()], d - n, st)
                                    for s, d, n, st in zip(starts, v.shape, sizes, strides)])
        where = self._per_run_base(v)
        out = np.empty(tuple(sizes), dtype=object)
        for idx in np.ndindex(*sizes):
            out[idx] = self._load_per_run(v, where, off, sum(i * st for i, st in zip(idx, strides)))
        return Val(tuple(sizes), v.kind, True, out)

    def _gather_per_run(self, v: Val, ix: Val, params, avals) -> Val:
        """A gather whose indices differ between runs (a table looked up by a run's own state): each lane loads its
        own element (``GATHER*`` of the prelude), the start indices clamped into range as XLA clamps them."""
        dn, sizes = params["dimension_numbers"], params["slice_sizes"]
        if "FILL" in str(params.get("mode", "")):
            raise Unsupported("a gather with per-run indices that fills out-of-bounds ones (use mode='clip')")
        out_shape = tuple(avals[0].shape)
        offset_dims, collapsed, smap = tuple(dn.offset_dims), tuple(dn.collapsed_slice_dims), tuple(dn.start_index_map)
        batch_dims = [d for d in range(len(out_shape)) if d not in offset_dims]
        kept = [d for d in range(len(v.shape)) if d not in collapsed]
        strides = _strides(v.shape)
        ixel = as_vary(ix, True)
        starts_cache = {}

        def start_offset(g):  # one per gathered row
            if g not in starts_cache:
                starts_cache[g] = self._offset_per_run([(ixel[g + (k,)], v.shape[d] - sizes[d], strides[d])
                                                        for k, d in enumerate(smap)])
            return starts_cache[g]

        where = self._per_run_base(v)
        out = np.empty(out_shape, dtype=object)
        for o in np.ndindex(*out_shape):
            static = sum(o[offset_dims[j]] * strides[d] for j, d in enumerate(kept))
            out[o] = self._load_per_run(v, where, start_offset(tuple(o[d] for d in batch_dims)), static)
        return Val(out_shape, v.kind, True, out)

    def _gather_static(self, v: Val, ranges, aval) -> Val:
        grid = np.ix_(*ranges)
        flat = sum(g * s for g, s in zip(grid, _strides(v.shape)))
        out = np.vectorize(lambda i: self.em.tmp(v.kind, v.vary, v.load(str(int(i)))), otypes=[object])(flat)
        return Val(tuple(out.shape), v.kind, v.vary, out)

    def op_dynamic_update_slice(self, ins, params, avals):
        v, upd, starts = ins[0], ins[1], ins[2:]
        vary = v.vary or upd.vary
        st = [self._index(s, d - n) for s, d, n in zip(starts, v.shape, upd.shape)]
        el = np.array(as_vary(v, vary), dtype=object)
        uel = as_vary(upd, vary)
        if all(isinstance(x, int) for x in st):
            el[tuple(slice(a, a + n) for a, n in zip(st, upd.shape))] = uel
            return Val(v.shape, v.kind, vary, el)
        strides = _strides(v.shape)
        off = self.em.tmp("i", False, " + ".join(f"({x}) * {s}LL" for x, s in zip(st, strides)))
        name = self.em.fresh("m")
        self.em.lines.append(f"{ctype(v.kind, vary)} {name}[{max(1, el.size)}] = {{{', '.join(el.ravel())}}};")
        for idx in np.ndindex(*upd.shape):
            c = sum(i * s for i, s in zip(idx, strides))
            self.em.lines.append(f"{name}[{off} + {c}] = {uel[idx]};")
        out = np.array([self.em.tmp(v.kind, vary, f"{name}[{i}]") for i in range(el.size)], dtype=object)
        return Val(v.shape, v.kind, vary, out.reshape(v.shape))

    def op_gather(self, ins, params, avals):
        v, ix = ins
        dn, sizes = params["dimension_numbers"], params["slice_sizes"]
        if getattr(dn, "operand_batching_dims", ()):
            raise Unsupported("a gather with batching dimensions")
        if ix.vary:
            return self._gather_per_run(v, ix, params, avals)
        mode = str(params.get("mode", ""))
        out_shape = tuple(avals[0].shape)
        offset_dims, collapsed, smap = tuple(dn.offset_dims), tuple(dn.collapsed_slice_dims), tuple(dn.start_index_map)
        batch_dims = [d for d in range(len(out_shape)) if d not in offset_dims]
        kept = [d for d in range(len(v.shape)) if d not in collapsed]
        strides = _strides(v.shape)
        ixel = ix.elements() if ix.known is None else None
        starts_cache = {}

        def starts(g):
            if g not in starts_cache:
                st = [0] * len(v.shape)
                for k, d in enumerate(smap):
                    hi = v.shape[d] - sizes[d]
                    if ix.known is not None:
                        raw = int(ix.known[g + (k,)])
                        if "FILL" in mode and not 0 <= raw <= hi:
                            raise Unsupported("a gather that fills out-of-bounds indices")
                        st[d] = int(np.clip(raw, 0, hi))
                    else:
                        st[d] = self.em.tmp("i", False, f"s_mini(s_maxi((long long)({ixel[g + (k,)]}), 0LL), {hi}LL)")
                starts_cache[g] = st
            return starts_cache[g]

        base, mem = (None, True) if ix.known is not None else self._base(v)
        src = v.elements() if (ix.known is not None and v.el is not None) else None
        out = np.empty(out_shape, dtype=object)
        for o in np.ndindex(*out_shape):
            st = starts(tuple(o[d] for d in batch_dims))
            pos = list(st)
            for j, d in enumerate(kept):
                pos[d] = (pos[d], o[offset_dims[j]])
            static = sum((p[1] if isinstance(p, tuple) else 0) * s for p, s in zip(pos, strides))
            dyn = [((p[0] if isinstance(p, tuple) else p), s) for p, s in zip(pos, strides)]
            if all(isinstance(x, int) for x, _ in dyn):
                flat = static + sum(x * s for x, s in dyn)
                out[o] = src.ravel()[flat] if src is not None else self.em.tmp(v.kind, v.vary, v.load(str(flat)))
            else:
                expr = " + ".join([f"({x}) * {s}LL" for x, s in dyn if not (isinstance(x, int) and x == 0)] + [str(static)])
                out[o] = self.em.tmp(v.kind, v.vary, self._read(v, base, mem, expr))
        return Val(out_shape, v.kind, v.vary, out)

    def op_scatter(self, ins, params, avals, combine=None):
        """``x.at[i].set(u)`` (and ``.add`` with ``combine``) at run-independent indices; out-of-bounds
        updates are dropped (FILL_OR_DROP) or clamped (CLIP) as in XLA."""
        v, ix, upd = ins[:3]
        dn = params["dimension_numbers"]
        if getattr(dn, "operand_batching_dims", ()) or ix.vary:
            raise Unsupported("a scatter with batching dimensions or per-run indices")
        mode = str(params.get("mode", ""))
        vary = v.vary or upd.vary
        el = np.array(as_vary(v, vary), dtype=object)
        uel = as_vary(upd, vary)
        window, inserted, to_operand = (tuple(dn.update_window_dims), tuple(dn.inserted_window_dims),
                                        tuple(dn.scatter_dims_to_operand_dims))
        scatter_dims = [d for d in range(upd.el.ndim if upd.el is not None else len(upd.shape)) if d not in window]
        kept = [d for d in range(len(v.shape)) if d not in inserted]
        wsize = {d: 1 for d in range(len(v.shape))}
        for j, d in enumerate(kept):
            wsize[d] = upd.shape[window[j]]
        strides = _strides(v.shape)
        ixel = ix.elements()
        dynamic = ix.known is None
        name = None
        if dynamic:
            name = self.em.fresh("m")
            self.em.lines.append(f"{ctype(v.kind, vary)} {name}[{max(1, el.size)}] = {{{', '.join(el.ravel())}}};")
        for u in np.ndindex(*upd.shape):
            g = tuple(u[d] for d in scatter_dims)
            pos, checks = [], []
            for d in range(len(v.shape)):
                off = u[window[kept.index(d)]] if d in kept else 0
                if d in to_operand:
                    k = to_operand.index(d)
                    hi = v.shape[d] - wsize[d]
                    if not dynamic:
                        raw = int(ix.known[g + (k,)])
                        if "CLIP" in mode:
                            raw = int(np.clip(raw, 0, hi))
                        elif not 0 <= raw <= hi:
                            pos = None
                            break
                        pos.append(raw + off)
                    else:
                        e = f"(long long)({ixel[g + (k,)]})"
                        if "CLIP" in mode:
                            e = f"s_mini(s_maxi({e}, 0LL), {hi}LL)"
                        elif "PROMISE" not in mode:
                            checks.append(f"({e}) >= 0 && ({e}) <= {hi}LL")
                        pos.append(f"{e} + {off}")
                else:
                    pos.append(off)
            if pos is None:
                continue
            if not dynamic:
                i = tuple(pos)
                el[i] = uel[u] if combine is None else self.em.tmp(
                    v.kind, vary, self.em.scalar_op(combine, [el[i], uel[u]], [v.kind] * 2, vary, v.kind, {}))
                continue
            flat = " + ".join(f"({x}) * {st}LL" for x, st in zip(pos, strides))
            rhs = uel[u] if combine is None else self.em.scalar_op(combine, [f"{name}[{flat}]", uel[u]], [v.kind] * 2,
                                                                  vary, v.kind, {})
            guard = f"if ({' && '.join(checks)}) " if checks else ""
            self.em.lines.append(f"{guard}{name}[{flat}] = {rhs};")
        if dynamic:
            el = np.array([self.em.tmp(v.kind, vary, f"{name}[{i}]") for i in range(el.size)],
                          dtype=object).reshape(v.shape)
        return Val(tuple(v.shape), v.kind, vary, el)

    def op_scatter_add(self, ins, params, avals):
        return self.op_scatter(ins, params, avals, combine="add")

    def op_dot_general(self, ins, params, avals):
        (lc, rc), (lb, rb) = params["dimension_numbers"]
        lhs, rhs = ins
        vary = lhs.vary or rhs.vary
        L, R = as_vary(lhs, vary), as_vary(rhs, vary)
        lf = [d for d in range(L.ndim) if d not in lc and d not in lb]
        rf = [d for d in range(R.ndim) if d not in rc and d not in rb]
        nb = int(np.prod([L.shape[d] for d in lb], dtype=np.int64))
        nk = int(np.prod([L.shape[d] for d in lc], dtype=np.int64))
        Lt = L.transpose(list(lb) + lf + list(lc)).reshape(nb, -1, nk)
        Rt = R.transpose(list(rb) + rf + list(rc)).reshape(nb, -1, nk)
        kind = kind_of(avals[0])
        out = np.empty((nb, Lt.shape[1], Rt.shape[1]), dtype=object)
        for b, i, j in np.ndindex(*out.shape):
            if nk == 0:
                out[b, i, j] = widen(literal(0, kind), kind) if vary else literal(0, kind)
                continue
            terms = [k for k in range(nk) if not (isinstance(Lt[b, i, k], Zero) or isinstance(Rt[b, j, k], Zero))]
            if not terms:  # every product has a known zero factor
                out[b, i, j] = ZERO[vary]
                continue
            acc = self.em.tmp(kind, vary, f"({Lt[b, i, terms[0]]} * {Rt[b, j, terms[0]]})")
            for k in terms[1:]:
                acc = self.em.tmp(kind, vary, f"({acc} + {Lt[b, i, k]} * {Rt[b, j, k]})")
            out[b, i, j] = acc
        return Val(tuple(avals[0].shape), kind, vary, out.reshape(avals[0].shape))

    # ---- control flow
    def cond(self, ins, params, avals) -> list[Val]:
        """lax.cond / switch: a known index picks its branch; a shared one runs only its branch (:meth:`branch`); a
        per-run one of two branches runs each that some run of the tile takes (:meth:`branch_per_run`); otherwise
        every branch runs and the outputs are selected."""
        index, ops = ins[0], ins[1:]
        branches = params["branches"]
        if index.known is not None:
            return self.closed(branches[int(np.clip(int(index.known), 0, len(branches) - 1))], ops)
        small = all(0 < int(np.prod(a.shape, dtype=np.int64)) <= SMALL for a in avals)
        if not index.vary and small:
            return self.branch(index, ops, branches, avals)
        if len(branches) == 2 and small:
            return self.branch_per_run(index, ops, branches, avals)
        return self.evaluate_all(index, ops, branches, avals)

    def evaluate_all(self, index: Val, ops, branches, avals) -> list[Val]:
        """Every branch, then each output selected by the index."""
        outs = [self.closed(b, ops) for b in branches]
        idx = index
        if index.kind == "i" and len(branches) > 1:  # lax.switch clamps its index
            idx = self.elementwise("clamp", [const_val(np.int64(0)), index, const_val(np.int64(len(branches) - 1))],
                                   _Aval((), np.int64), {})
        return [self.select_n([idx] + [o[j] for o in outs], avals[j]) for j in range(len(avals))]

    def _collect(self, fn):
        """The statements ``fn()`` emits, collected apart (returned with its result), not placed yet."""
        saved = self.em.lines
        self.em.lines = []
        try:
            return self.em.lines, fn()
        finally:
            self.em.lines = saved

    def _declare(self, avals, vary) -> tuple[list[str], list[np.ndarray]]:
        kinds = [kind_of(a) for a in avals]
        names = []
        for j, a in enumerate(avals):
            el = np.array([self.em.fresh("c") for _ in range(int(np.prod(a.shape, dtype=np.int64)))], dtype=object)
            self.em.lines.append(f"{ctype(kinds[j], vary[j])} {', '.join(el)};")
            names.append(el.reshape(tuple(a.shape)))
        return kinds, names

    def _assign(self, names, outs, vary) -> None:
        for j, o in enumerate(outs):
            for name, val in zip(names[j].ravel(), np.broadcast_to(as_vary(o, vary[j]), names[j].shape).ravel()):
                self.em.lines.append(f"{name} = {val};")

    def branch_per_run(self, index: Val, ops, branches, avals) -> list[Val]:
        """A two-way cond on a per-run predicate (a run that saturates its thrusters): each branch runs only if some
        run of the tile takes it (C ``if`` blocks), and each output is that branch's, or a select where they differ.
        A branch whose function is named ``rare_*`` (:func:`rare`) is told to the compiler to be seldom taken
        (``__builtin_expect``). Unmarked, such a block slows the common path even where no tile takes it: the
        compiler lays out code and registers for both (the SOSMC loop took 1.35 x as long, BENCHMARKS.md,
        sixteenth round)."""
        vary = [True] * len(avals)
        x = as_vary(index, True).reshape(())[()]
        if index.kind == "b":  # a lane mask -1/0 as 1/0
            e = self.em.tmp("i", True, f"(-({x}))")
        elif x in self.zero_one:  # already 0 or 1 (lax.cond's predicate): the clamp would change nothing
            e = x
        else:  # lax.switch clamps its index
            e = self.em.tmp("i", True, f"v_mini(v_maxi((vi)({x}), BI(0LL)), BI(1LL))")
        tests = [f"v_any_eq({e}, {i}LL)" for i in range(2)]  # some run of the tile takes branch i
        taken = [self.em.tmp("i", False, f"__builtin_expect({t}, 0)" if rare(b) else t) for t, b in zip(tests, branches)]
        kinds, results = None, []
        for i, b in enumerate(branches):
            lines, outs = self._collect(lambda b=b: self.closed(b, ops))
            kinds, names = self._declare(avals, vary)
            self.em.lines.append(f"if ({taken[i]}) {{")
            self.em.lines.extend(lines)
            self._assign(names, outs, vary)
            self.em.lines.append("}")
            results.append(names)
        mask = self.em.tmp("i", True, f"({e} != 0)")
        out = []
        for j, a in enumerate(avals):
            blend = "vseld" if kinds[j] == "f" else "vseli"
            el = np.empty(tuple(a.shape), dtype=object)
            for idx in np.ndindex(*a.shape):
                o0, o1 = results[0][j][idx], results[1][j][idx]  # only the branch taken is read
                el[idx] = self.em.tmp(kinds[j], True, f"(!{taken[1]} ? {o0} : !{taken[0]} ? {o1} : {blend}({mask}, {o1}, {o0}))")
            out.append(Val(tuple(a.shape), kinds[j], True, el))
        return out

    def branch(self, index: Val, ops, branches, avals) -> list[Val]:
        """A cond on an index the runs share (a step number): C ``if`` blocks, so only the branch taken runs (a
        sensor sampled every few steps draws its noise at those steps only). Each branch's statements are
        collected apart, then placed in their block, assigning the outputs declared before it."""
        bodies = [self._collect(lambda b=b: self.closed(b, ops)) for b in branches]
        vary = [any(outs[j].vary for _, outs in bodies) for j in range(len(avals))]
        kinds, names = self._declare(avals, vary)
        e = index.elements().reshape(())[()]
        last = len(branches) - 1
        for i, (lines, outs) in enumerate(bodies):  # lax.switch clamps its index: the first and last take the rest
            if last == 0 or i == last:
                self.em.lines.append("{" if last == 0 else "else {")
            else:
                self.em.lines.append(f"{'if' if i == 0 else 'else if'} (({e}) {'<=' if i == 0 else '=='} {i}) {{")
            self.em.lines.extend(lines)
            self._assign(names, outs, vary)
            self.em.lines.append("}")
        return [Val(tuple(a.shape), kinds[j], vary[j], names[j]) for j, a in enumerate(avals)]

    def scan(self, ins, params, force_loop: bool = False, ys_to: list[str] | None = None) -> list[Val]:
        nc, nk, length = params["num_consts"], params["num_carry"], int(params["length"])
        body, reverse = params["jaxpr"], params["reverse"]
        consts, carry, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]
        if length <= UNROLL and not force_loop:
            steps = [None] * length
            for i in (range(length - 1, -1, -1) if reverse else range(length)):
                outs = self.closed(body, consts + carry + [self._row(x, i) for x in xs])
                carry, steps[i] = outs[:nk], outs[nk:]
            ys = [self._join([s[j] for s in steps], lambda a: np.stack(a, 0), _Aval((length,) + s0.shape, None, s0.kind))
                  for j, s0 in enumerate(steps[0] if steps else [])]
            return carry + ys
        return self.loop(consts, carry, xs, body, length, reverse, ys_to)

    def _row(self, x: Val, i) -> Val:
        """Row i of an array scanned over (its leading axis); i is an int or a C expression."""
        shape = tuple(x.shape[1:])
        if isinstance(i, int) and x.el is not None:
            return Val(shape, x.kind, x.vary, x.el[i], known=None if x.known is None else x.known[i])
        size = int(np.prod(shape, dtype=np.int64))
        base, mem = self._base(x) if x.el is not None else (x.mem, True)
        out = np.array([self.em.tmp(x.kind, x.vary, self._read(x, base, mem, f"({i}) * {size}LL + {j}"))
                        for j in range(size)], dtype=object)
        return Val(shape, x.kind, x.vary, out.reshape(shape))

    def loop(self, consts, init, xs, body, length: int, reverse: bool, ys_to: list[str] | None = None) -> list[Val]:
        """A scan as a C ``for`` loop: the carry in local arrays, the body emitted once. ``ys_to``: per per-step
        output, the name of the output buffer it is written to (step-major, runs innermost); else they are kept
        in local arrays."""
        nk = len(init)
        fixed = [v.vary for v in consts]
        cflags = [v.vary for v in init]
        while True:
            out = vary_of(body.jaxpr, fixed + cflags + [x.vary for x in xs])
            new = [a or b for a, b in zip(cflags, out[:nk])]
            if new == cflags:
                break
            cflags = new
        yflags = out[nk:]
        carries = []
        for v, fl in zip(init, cflags):
            name = self.em.fresh("c")
            el = as_vary(v, fl).ravel()
            self.em.lines.append(f"{ctype(v.kind, fl)} {name}[{max(1, el.size)}] = {{{', '.join(el) or '0'}}};")
            carries.append(Val(v.shape, v.kind, fl, np.array([f"{name}[{i}]" for i in range(el.size)],
                                                             dtype=object).reshape(v.shape)))
        yavals = [a for a in body.jaxpr.outvars[nk:]]
        if ys_to is not None:
            yflags = [True] * len(yavals)
        ys = []
        for i, (a, fl) in enumerate(zip(yavals, yflags)):
            size = int(np.prod(a.aval.shape, dtype=np.int64)) * length
            name = self.em.fresh("y") if ys_to is None else ys_to[i]
            if ys_to is None:
                self.em.lines.append(f"{ctype(kind_of(a.aval), fl)} {name}[{max(1, size)}];")
            ys.append(Val((length,) + tuple(a.aval.shape), kind_of(a.aval), fl, mem=name))
        k = self.em.fresh("k")
        self.em.lines.append(f"for (long long {k} = 0; {k} < {length}LL; ++{k}) {{")
        row = f"({length - 1}LL - {k})" if reverse else k
        outs = self.closed(body, list(consts) + carries + [self._row(x, row) for x in xs])
        news = []
        for o, c in zip(outs[:nk], carries):
            if o.vary and not c.vary:
                raise Unsupported("a carry that the analysis took as shared varies")  # vary_of is conservative
            news.append([self.em.tmp(c.kind, c.vary, e) for e in as_vary(o, c.vary).ravel()])
        for o, y in zip(outs[nk:], ys):  # before the carry moves on: an output may be the carry itself
            rs = int(np.prod(o.shape, dtype=np.int64))
            for j, e in enumerate(as_vary(o, y.vary).ravel()):
                if ys_to is None:
                    self.em.lines.append(f"{y.mem}[({row}) * {rs}LL + {j}] = {e};")
                else:
                    store = "STV" if y.kind == "f" else "STI"
                    self.em.lines.append(f"{store}({y.mem} + (({row}) * {rs}LL + {j}) * LANES, {e});")
        for c, vals in zip(carries, news):
            for dst, src in zip(c.el.ravel(), vals):
                self.em.lines.append(f"{dst} = {src};")
        self.em.lines.append("}")
        return carries + [Val(y.shape, y.kind, y.vary, mem=y.mem, local=ys_to is None) for y in ys]


class _Aval:
    """The shape and kind of a value made inside the generator (stacked scan outputs, a clamped index)."""

    def __init__(self, shape, dtype, kind=None):
        self.shape = tuple(shape)
        self.dtype = dtype if dtype is not None else {"f": np.float64, "i": np.int64, "b": np.bool_, "u": np.uint32,
                                                      "U": np.uint64}[kind]


# --------------------------------------------------------------------------- the kernel
PRELUDE = r"""/* generated by sosmc.sim.native from the jaxpr of the closed loop; do not edit */
#include <math.h>
#include <string.h>
#include <stdlib.h>
#define LANES {lanes}
typedef double vd __attribute__((vector_size(8 * LANES)));
typedef long long vi __attribute__((vector_size(8 * LANES)));
static inline vd BD(double x) {{ return (vd){{{bd}}}; }}
static inline vi BI(long long x) {{ return (vi){{{bd}}}; }}
static inline vd LDV(const double *p) {{ vd r; memcpy(&r, p, sizeof r); return r; }}
static inline vi LDI(const long long *p) {{ vi r; memcpy(&r, p, sizeof r); return r; }}
static inline void STV(double *p, vd v) {{ memcpy(p, &v, sizeof v); }}
static inline void STI(long long *p, vi v) {{ memcpy(p, &v, sizeof v); }}
static inline long long d2i(double x) {{ long long r; memcpy(&r, &x, sizeof r); return r; }}
static inline double i2d(long long x) {{ double r; memcpy(&r, &x, sizeof r); return r; }}
static inline vd vseld(vi m, vd a, vd b) {{ return (vd)((m & (vi)a) | (~m & (vi)b)); }}
static inline vi vseli(vi m, vi a, vi b) {{ return (m & a) | (~m & b); }}
/* max and min propagate NaN, as XLA's do */
static inline double s_maxd(double a, double b) {{ return (a > b || a != a) ? a : b; }}
static inline double s_mind(double a, double b) {{ return (a < b || a != a) ? a : b; }}
static inline double maxd(double a, double b) {{ return s_maxd(a, b); }}
static inline double mind(double a, double b) {{ return s_mind(a, b); }}
static inline long long s_maxi(long long a, long long b) {{ return a > b ? a : b; }}
static inline long long s_mini(long long a, long long b) {{ return a < b ? a : b; }}
static inline vd v_maxd(vd a, vd b) {{ return vseld((a > b) | (a != a), a, b); }}
static inline vd v_mind(vd a, vd b) {{ return vseld((a < b) | (a != a), a, b); }}
static inline vi v_maxi(vi a, vi b) {{ return vseli(a > b, a, b); }}
static inline vi v_mini(vi a, vi b) {{ return vseli(a < b, a, b); }}
static inline vd v_fabs(vd a) {{ return (vd)((vi)a & BI(0x7fffffffffffffffLL)); }}
static inline vi vabsi(vi a) {{ return vseli(a < 0, -a, a); }}
static inline double sgn(double x) {{ return x > 0 ? 1.0 : (x < 0 ? -1.0 : x); }}
static inline double rsqrt(double x) {{ return 1.0 / sqrt(x); }}
static inline double logistic(double x) {{ return 1.0 / (1.0 + exp(-x)); }}
#define LANEWISE1(fn) static inline vd v_##fn(vd a) {{ vd r; for (int l = 0; l < LANES; l++) r[l] = fn(a[l]); return r; }}
#define LANEWISE2(fn) static inline vd v_##fn(vd a, vd b) {{ vd r; for (int l = 0; l < LANES; l++) r[l] = fn(a[l], b[l]); return r; }}
/* rint and floor without a loop over lanes: adding and removing 1.5 * 2^52 rounds to the nearest integer, ties
   to even (the default rounding mode), for |x| < 2^51; larger doubles are integers already */
static inline vd v_rint(vd x) {{ const vd big = BD(6755399441055744.0); const vi sign = BI(-0x7fffffffffffffffLL - 1);
    vd r = (vd)((((vi)((x + big) - big)) & ~sign) | ((vi)x & sign));  /* keep x's sign: rint(-0.3) is -0.0 */
    return vseld(v_fabs(x) < BD(2251799813685248.0), r, x); }}
static inline vd v_floor(vd x) {{ vd r = v_rint(x); return vseld(r > x, r - BD(1.0), r); }}
LANEWISE1(ceil) LANEWISE1(round) LANEWISE1(sqrt) LANEWISE1(exp) LANEWISE1(log)
LANEWISE1(log1p) LANEWISE1(expm1) LANEWISE1(tanh) LANEWISE1(sin) LANEWISE1(cos) LANEWISE1(tan) LANEWISE1(atan)
LANEWISE1(asin) LANEWISE1(acos) LANEWISE1(sinh) LANEWISE1(cosh) LANEWISE1(cbrt) LANEWISE1(exp2) LANEWISE1(erf)
LANEWISE1(sgn) LANEWISE1(rsqrt) LANEWISE1(logistic)
LANEWISE2(pow) LANEWISE2(atan2) LANEWISE2(nextafter) LANEWISE2(fmod)
"""

# Parts of the prelude that only some loops use (those with random draws or table lookups), each added where the
# body names it, so that the C of every other loop, and the digest of every shipped kernel, stays as it was.
PRELUDE_PARTS = [
    ("(vu)", r"""typedef unsigned long long vu __attribute__((vector_size(8 * LANES)));
"""),
    ("_tokey(", r"""static inline long long s_tokey(double x) {{ long long i = d2i(x); return i ^ ((i >> 63) & 0x7fffffffffffffffLL); }}
static inline vi v_tokey(vd x) {{ vi i = (vi)x; return i ^ ((i >> 63) & BI(0x7fffffffffffffffLL)); }}
"""),
    ("GATHER", r"""/* per-lane loads at per-lane element offsets: from a strided varying buffer (M), a local array of vectors (L),
   or a shared array (U) */
#define GATHER_FN(N, VT, T, EXPR) static inline VT N(const T *p, vi off) {{ VT r; \
    for (int l = 0; l < LANES; l++) r[l] = EXPR; return r; }}
GATHER_FN(GATHERMD, vd, double, p[off[l] * LANES + l]) GATHER_FN(GATHERMI, vi, long long, p[off[l] * LANES + l])
GATHER_FN(GATHERLD, vd, vd, p[off[l]][l]) GATHER_FN(GATHERLI, vi, vi, p[off[l]][l])
GATHER_FN(GATHERUD, vd, double, p[off[l]]) GATHER_FN(GATHERUI, vi, long long, p[off[l]])
"""),
    ("_f2i", r"""/* float to integer as XLA converts: saturating at the target's range, NaN to 0 */
static inline long long s_f2i64(double x) {{ return x != x ? 0 : x >= 9223372036854775808.0 ? 0x7fffffffffffffffLL
    : x <= -9223372036854775808.0 ? (-0x7fffffffffffffffLL - 1) : (long long)x; }}
static inline vi v_f2i64(vd x) {{ vd c = v_mind(v_maxd(x, BD(-9223372036854775808.0)), BD(9223372036854774784.0));
    vi r = __builtin_convertvector(vseld(x == x, c, BD(0.0)), vi);
    return vseli(x >= BD(9223372036854775808.0), BI(0x7fffffffffffffffLL), r); }}
static inline long long s_f2i32(double x) {{ return x != x ? 0 : x >= 2147483647.0 ? 2147483647LL
    : x <= -2147483648.0 ? -2147483648LL : (long long)x; }}
static inline vi v_f2i32(vd x) {{ vd c = v_mind(v_maxd(x, BD(-2147483648.0)), BD(2147483647.0));
    return __builtin_convertvector(vseld(x == x, c, BD(0.0)), vi); }}
"""),
    ("v_any_eq(", r"""/* whether some lane equals v: a compare and an OR over the lanes, without a branch per lane */
static inline long long v_any_eq(vi a, long long v) {{ vi m = (a == BI(v)); long long r = 0;
    for (int l = 0; l < LANES; l++) r |= m[l];
    return r != 0; }}
"""),
    ("tf2x32", r"""/* Threefry-2x32, 20 rounds (Salmon et al. 2011; JAX's threefry2x32): uint32 words held in 64-bit ints */
#define TF_ROUND(r) x0 = (x0 + x1) & 0xffffffffLL; x1 = ((x1 << (r)) | (x1 >> (32 - (r)))) & 0xffffffffLL; x1 ^= x0;
#define TF_GROUP(a, b, c, d, ka, kb, i) TF_ROUND(a) TF_ROUND(b) TF_ROUND(c) TF_ROUND(d) \
    x0 = (x0 + ka) & 0xffffffffLL; x1 = (x1 + kb + (i)) & 0xffffffffLL;
#define TF_BODY TF_T k2 = k0 ^ k1 ^ 0x1BD11BDALL; x0 = (x0 + k0) & 0xffffffffLL; x1 = (x1 + k1) & 0xffffffffLL; \
    TF_GROUP(13, 15, 26, 6, k1, k2, 1) TF_GROUP(17, 29, 16, 24, k2, k0, 2) TF_GROUP(13, 15, 26, 6, k0, k1, 3) \
    TF_GROUP(17, 29, 16, 24, k1, k2, 4) TF_GROUP(13, 15, 26, 6, k2, k0, 5) *y0 = x0; *y1 = x1;
#define TF_T vi
static inline void tf2x32v(vi k0, vi k1, vi x0, vi x1, vi *y0, vi *y1) {{ TF_BODY }}
#undef TF_T
#define TF_T long long
static inline void tf2x32s(long long k0, long long k1, long long x0, long long x1, long long *y0, long long *y1) {{ TF_BODY }}
#undef TF_T
"""),
]

ENTRY = "sosmc_kernel"


def scan_program(params, in_avals, in_vary, lanes: int = 8, zeros=None) -> Program:
    """The C of one ``scan`` equation (the closed loop): ``sosmc_kernel(first, end, in, out)`` runs it for
    tiles ``first`` to ``end - 1`` of ``lanes`` runs each (tiles are independent: threads may share them out).

    ``in``: one buffer per scan operand, in the equation's order; a varying operand of s elements holds,
    per tile, s groups of ``lanes`` values (element-major, runs innermost), a uniform one its s values.
    Floats are doubles, ints and bools 64-bit ints (a varying bool is a lane mask, -1 true). ``out``: the
    final carry, laid out alike, then the per-step outputs, each varying (per tile, steps x elements groups of
    ``lanes`` values).

    ``zeros``: per operand, None or a boolean mask of the entries of a small shared float operand that
    are exactly zero (a vehicle's or a controller's matrices); the kernel is specialised on them (no
    products with them are computed, :func:`fold_zero`) and serves only operands with zeros exactly
    there (:class:`sosmc.sim.native.Kernel` checks at every call).
    """
    nk = params["num_carry"]
    body = params["jaxpr"]
    length = int(params["length"])
    em = Emitter()
    tr = Translator(em)
    kinds = [kind_of(a) for a in in_avals]
    shapes = [tuple(a.shape) for a in in_avals]
    ins = []
    for j, (k, shape, fl) in enumerate(zip(kinds, shapes, in_vary)):
        size = int(np.prod(shape, dtype=np.int64))
        base = "double" if k == "f" else "long long"
        tile = f" + tile * {size}LL * LANES" if fl else ""
        em.lines.append(f"const {base} *p{j} = (const {base} *)in[{j}]{tile};")
        v = Val(shape, k, fl, mem=f"p{j}")
        if size <= SMALL:  # small operands are read once per tile
            zero = zeros[j] if zeros is not None and zeros[j] is not None else np.zeros(size, bool)
            el = np.array([ZERO[fl] if z else em.tmp(k, fl, v.load(str(i))) for i, z in enumerate(np.ravel(zero))],
                          dtype=object).reshape(shape)
            v = Val(shape, k, fl, el)
        ins.append(v)
    ys_to = []
    for j, a in enumerate(body.jaxpr.outvars[nk:]):  # per-step outputs go straight to their buffers
        base = "double" if kind_of(a.aval) == "f" else "long long"
        size = int(np.prod(a.aval.shape, dtype=np.int64)) * length
        ys_to.append(f"ys{j}")
        em.lines.append(f"{base} *ys{j} = ({base} *)out[{nk + j}] + tile * {size}LL * LANES;")
    outs = tr.scan(ins, params, force_loop=True, ys_to=ys_to)
    out_vary = [o.vary for o in outs]
    for j, o in enumerate(outs[:nk]):
        base = "double" if o.kind == "f" else "long long"
        size = o.size
        tile = f" + tile * {size}LL * LANES" if o.vary else ""
        em.lines.append(f"{{ {base} *q = ({base} *)out[{j}]{tile};")
        for i, e in enumerate(o.elements().ravel()):
            if o.vary:
                em.lines.append(f"ST{'V' if o.kind == 'f' else 'I'}(q + {i}LL * LANES, {e});")
            else:
                em.lines.append(f"q[{i}] = {e};")
        em.lines.append("}")
    body_c = "\n    ".join(em.lines)
    prelude = PRELUDE + "".join(text for needle, text in PRELUDE_PARTS if needle in body_c)
    source = (prelude.format(lanes=lanes, bd=", ".join(["x"] * lanes))
              + f"\nvoid {ENTRY}(long long first, long long end, const void *const *in, void *const *out)\n{{\n"
              + "  for (long long tile = first; tile < end; ++tile) {\n    " + body_c + "\n  }\n}\n")
    return Program(source, list(in_vary), kinds, shapes, out_vary, [o.kind for o in outs],
                   [tuple(o.shape) for o in outs],
                   lanes, {"statements": len(em.lines)})
