"""sin, cos, tan, tanh and erfinv in float64 as range reduction plus polynomials, for the compiled loop.

Why: XLA on the CPU evaluates ``jnp.sin``, ``jnp.cos`` and ``jnp.tanh`` in float64 as calls into
a scalar library, one element at a time, so a batched closed loop that calls them cannot be
vectorised across its runs (BENCHMARKS.md). These versions use only additions, multiplications,
one division (tanh, for either branch), rounding and selects, which XLA fuses and vectorises like any other
elementwise arithmetic. They are accurate to the last bits: within 1 ulp of NumPy's values for
sin and cos, 2 for tanh and 3 for tan (tested over wide ranges, tests/test_elementary.py), so
results agree with the library functions to rounding.

- sin, cos: the argument is reduced to r = x - n pi/2 with |r| <= pi/4 in double-double
  (pi/2 split into 33-bit pieces, Cody and Waite; every product n * piece is exact), then the
  minimax kernels of fdlibm on [-pi/4, pi/4] evaluate sin(r) and cos(r), carrying r's low part,
  and the quadrant n mod 4 picks and signs them. Exact reduction needs |n| < 2^20, i.e.
  |x| < 2^20 pi/2 ~ 1.6e6 rad; the model's arguments (angles, w t for runs of hours) are far
  inside it.
- tanh: x + x z P(z)/Q(z) (z = x^2, Cephes' rational form) for |x| < 0.625, else
  1 - 2/(e^{2|x|} + 1) with exp by fdlibm's reduction e^y = 2^k e^r and e^r as one quotient, so
  that either branch is a single division (a vector division costs many multiplications);
  +-1 beyond |x| = 22. Where all its arguments are below 0.625 the rational runs alone (:func:`tanh_each`).
- erfinv: x P(w) in w = -log((1 - |x|)(1 + |x|)) for |x| < 0.998, else +-Q(sqrt w), P and Q Chebyshev
  series of this project's own fit (tools/fit_erfinv.py); :func:`normal` draws through it, so the noise and
  the current of the realism layer translate to C too.
- Derivatives are the analytic ones (``custom_jvp``: sin' = cos, cos' = -sin, tanh' = 1 - tanh^2),
  so automatic differentiation (the costate, DDP, gradients of a study) sees the same functions.
"""

from __future__ import annotations

import functools

import jax
from jax import lax
from jax.custom_batching import custom_vmap

import numpy as np

from .._jax import jnp

# pi/2 in three 33-bit pieces and a tail (fdlibm's pio2_1, pio2_2, pio2_3, pio2_3t)
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624871116645580e-21
_PIO2_3T = 8.47842766036889956997e-32
# minimax sin(x) ~ x + x^3 (S1 + x^2 (S2 + ...)) and cos on [-pi/4, pi/4] (fdlibm's __kernel_sin/__kernel_cos)
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
# tanh on |x| < 0.625 (Cephes): x + x z P(z) / Q(z), Q monic
_TANH_P = (-9.64399179425052238628e-01, -9.92877231001918586564e+01, -1.61468768441708447952e+03)
_TANH_Q = (1.12811678491632931402e+02, 2.23548839060100448583e+03, 4.84406305325125486048e+03)
# exp (fdlibm): ln 2 in a 32-bit head and a tail, and the minimax R(r^2) of e^r's rational form
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
_E = (1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05,
      -1.65339022054652515390e-06, 4.13813679705723846039e-08)

# log (fdlibm's e_log): log(1 + f) = f - f^2/2 + s (f^2/2 + R(z)), s = f / (2 + f), z = s^2, R's minimax Lg1..Lg7
_LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01, 2.222219843214978396e-01,
       1.818357216161805012e-01, 1.531383769920937332e-01, 1.479819860511658591e-01)
# erfinv: Chebyshev coefficients (c0 halved) of erfinv(x)/x in w = -log(1 - x^2) on [0, 6.25], and of erfinv(x)
# in s = sqrt(w) on [2.5, 4] and [4, 6.125] (this project's own fit, computed at 50 digits with mpmath:
# tools/fit_erfinv.py); truncated where the next coefficient is below 3e-18 of the function
_ERFINV_W = (1.6304220989459326, 0.7315674456742257, -0.021235032142504585, -0.0065808875424494635,
    0.0019488711426908524, -0.00014158343386374536, -4.9292864636180004e-05, 1.4752887929042498e-05,
    -6.111918603258194e-07, -5.106997335480761e-07, 1.159027723297735e-07, 1.4907998843194937e-09,
    -5.244776785530681e-09, 8.51790549109762e-10, 7.917020592973908e-11, -5.0994281737154326e-11,
    5.436227530231317e-12, 1.292282189751795e-12, -4.656064719044143e-13, 2.4256976317675218e-14,
    1.6403697972051414e-14, -3.94956069090147e-15, -3.9036001761416307e-17, 1.83129083527959e-16,
    -3.03580260263594e-17, -2.8782301773959922e-18, 1.8669320251663633e-18)
_ERFINV_S1 = (3.085256800364512, 0.7533235235903275, 0.001445376099078788, -0.00027356554676226467,
    3.435667118034053e-05, -2.994454178621892e-06, 4.689744071095691e-08, 4.749091968944691e-08,
    -1.0923562236171123e-08, 1.1751702622810708e-09, 1.7763003973837264e-11, -3.0715179911528854e-11,
    5.322832515351095e-12, -2.6340110640861986e-13, -7.354037722962299e-14, 1.8800827059018274e-14,
    -1.6682789659089529e-15, -1.1549842774231176e-16, 5.583279849615506e-17, -7.407841088150162e-18,
    1.3919531963515415e-19)
_ERFINV_S2 = (4.912984929321924, 1.0732301709483127, -5.2521889109071964e-05, -6.709890385301853e-05,
    1.2336532861581132e-05, -1.6809767707912068e-06, 2.0293731425636012e-07, -2.2822955904444047e-08,
    2.430963011874896e-09, -2.4383308191622184e-10, 2.1891088407503604e-11, -1.374940087691927e-12,
    -7.071423733425023e-14, 5.371638062013104e-14, -1.4437176138903124e-14, 2.9009557452366773e-15,
    -4.612490730191648e-16, 5.3231059254604786e-17, -2.4100302120131255e-18, -7.43750841160728e-19,
    2.5242949728929467e-19, -4.447014197039538e-20)

#: |x| below which sin and cos reduce their argument exactly (|n| < 2^20 quarter turns)
EXACT_REDUCTION = 2.0**20 * 1.5707963267948966


# The arithmetic calls jax.lax directly: the primitives that jax.numpy's operators record, without the jit wrapper
# each jax.numpy call is traced through (tracing these functions was half of tracing a closed loop). ``where`` and
# ``round`` stay jax.numpy's: XLA compiles their calls into a program slightly differently from the bare primitive
# (a last-bit change in tanh), and keeping them keeps every result the same to the bit.
_add, _sub, _mul, _div, _neg = lax.add, lax.sub, lax.mul, lax.div, lax.neg
_select, _round = jnp.where, jnp.round


def _horner(z, coeffs):
    out = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        out = _add(c, _mul(z, out))
    return out


def _two_sum(a, b):
    """(s, e) with s = fl(a + b) and a + b = s + e exactly (Knuth)."""
    s = _add(a, b)
    bb = _sub(s, a)
    return s, _add(_sub(a, _sub(s, bb)), _sub(b, bb))


def _reduce(x):
    """(n, r, r_lo): x = n pi/2 + r + r_lo, |r| <= ~pi/4, r + r_lo a double-double."""
    n = _round(_mul(x, _INV_PIO2))
    t = _sub(x, _mul(n, _PIO2_1))  # exact: n * _PIO2_1 has <= 53 bits and t is within a factor 2 of x (Sterbenz)
    hi, lo = _two_sum(t, _neg(_mul(n, _PIO2_2)))
    lo = _sub(lo, _add(_mul(n, _PIO2_3), _mul(n, _PIO2_3T)))
    r = _add(hi, lo)
    return n, r, _sub(lo, _sub(r, hi))


def _kernel_sin(x, y):
    z = _mul(x, x)
    v = _mul(z, x)
    r = _horner(z, _S[1:])
    return _sub(x, _sub(_sub(_mul(z, _sub(_mul(0.5, y), _mul(v, r))), y), _mul(v, _S[0])))


def _kernel_cos(x, y):
    z = _mul(x, x)
    r = _mul(z, _horner(z, _C))
    hz = _mul(0.5, z)
    w = _sub(1.0, hz)
    return _add(w, _add(_sub(_sub(1.0, w), hz), _sub(_mul(z, r), _mul(x, y))))


def _sincos(x):
    n, r, r_lo = _reduce(x)
    s, c = _kernel_sin(r, r_lo), _kernel_cos(r, r_lo)
    q = _sub(n, _mul(4.0, lax.floor(_mul(0.25, n))))  # n mod 4 in {0, 1, 2, 3}
    one, two = lax.eq(q, 1.0), lax.eq(q, 2.0)
    odd = lax.bitwise_or(one, lax.eq(q, 3.0))
    sin = _select(odd, c, s)
    cos = _select(odd, s, c)
    return _select(lax.ge(q, 2.0), _neg(sin), sin), _select(lax.bitwise_or(one, two), _neg(cos), cos)


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) in float64 from one range reduction, polynomial (vectorises); within 1 ulp for
    |x| < EXACT_REDUCTION."""
    return _sincos(jnp.asarray(x, dtype=float))


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (_mul(c, dx), _mul(_neg(s), dx))  # the functions themselves: derivatives of any order analytic


def sin(x):
    """sin(x) in float64 (:func:`sincos`)."""
    return sincos(x)[0]


def cos(x):
    """cos(x) in float64 (:func:`sincos`)."""
    return sincos(x)[1]


def tan(x):
    """tan(x) = sin(x) / cos(x), within 3 ulp."""
    s, c = sincos(x)
    return _div(s, c)


def tanh(x):
    """tanh(x) in float64, polynomial and rational with one division (vectorises); within 2 ulp."""
    return _tanh_each(jnp.asarray(x, dtype=float))[0]


def tanh_each(*xs):
    """(tanh(x) for x in xs), each as :func:`tanh`, with one branch for them all.

    Where every element of every x has |x| < 0.625 (a vehicle's velocities, a sliding surface near zero) only
    the near-zero rational runs, else :func:`rare_tanh_anywhere`: a branch in a single run (XLA's, and the
    compiled loop's, which takes it per tile of runs and tells the C compiler it is rare,
    sosmc.sim.native.emit.rare). Under ``vmap`` the batch branches as one, on every element of every run (its
    runs could need different branches, and a cond on a per-run predicate would compute both). On an accelerator
    nothing branches: :func:`rare_tanh_anywhere` runs (:func:`branch_pays`). Compiled by XLA, either gives the
    same bits (called eagerly, the cond runs compiled too, so eager values are the jitted ones; the compiled loop
    rounds as its compiler contracts multiply-adds, as everywhere in it).
    """
    return _tanh_each(*(jnp.asarray(x, dtype=float) for x in xs)) if xs else ()


@jax.custom_jvp
def _tanh_each(*xs):
    return _tanh_branches(*xs)


def branch_pays() -> bool:
    """Whether a branch inside a loop pays: on the CPU it does; on an accelerator XLA may bring the predicate back to
    the host at every step, so there (not measured yet: no GPU was lent) the form that serves every x runs."""
    return jax.default_backend() == "cpu"


@custom_vmap
def _tanh_branches(*xs):
    return _tanh_one_branch(xs)


@_tanh_branches.def_vmap
def _tanh_batched(axis_size, in_batched, *xs):
    """A cond on a per-run predicate would compute both branches and select: branch once for the whole batch."""
    return _tanh_one_branch(xs), tuple(in_batched)


def _tanh_one_branch(xs):
    """The near-zero rational alone where every element of every x is below 0.625, else the form for any x."""
    if not branch_pays():
        return rare_tanh_each(xs)
    near = functools.reduce(lax.bitwise_and, [jnp.all(lax.lt(lax.abs(x), 0.625)) for x in xs])
    return lax.cond(near, _tanh_near_zero_each, rare_tanh_each, xs)


@_tanh_each.defjvp
def _tanh_jvp(primals, tangents):
    ts = _tanh_each(*primals)
    return ts, tuple(_mul(_sub(1.0, _mul(t, t)), dx) for t, dx in zip(ts, tangents))


def _tanh_near_zero_each(xs):
    return tuple(_tanh_near_zero(x) for x in xs)


def rare_tanh_each(xs):
    return tuple(rare_tanh_anywhere(x) for x in xs)


def _tanh_near_zero(x):
    """x + x z P(z)/Q(z), z = x^2: tanh for |x| < 0.625 (Cephes)."""
    z = _mul(x, x)
    return _add(x, _mul(_mul(x, z), _div(_horner(z, _TANH_P[::-1]), _horner(z, _TANH_Q[::-1] + (1.0,)))))


def rare_tanh_anywhere(x):
    """tanh(x) for every x: the near-zero rational for |x| < 0.625, else 1 - 2/(e^y + 1) with y = 2|x| = k ln2 + r
    (fdlibm's reduction) and e^r = (2 + r + s)/(2 - r + s), s = r^2 R(r^2) (fdlibm's minimax), i.e.
    1 - 2 D / (2^k N + D). Both branches are a quotient, so one division serves either.
    """
    a = lax.abs(x)
    z = _mul(x, x)
    y = _mul(2.0, lax.min(a, 22.0))  # beyond 22, 1 - tanh < 2^-62: the quotient rounds 1 - q to 1
    k = _round(_mul(y, _INV_LN2))
    r = _sub(_sub(y, _mul(k, _LN2_HI)), _mul(k, _LN2_LO))  # exact head for the small k here
    t = _mul(r, r)
    s = _mul(t, _horner(t, _E))
    # 2^k from k's bits: k + 2^52 + 1023 (exact, 0 <= k <= 64) holds 1023 + k in its low mantissa bits, which
    # shifted into the exponent field are 2^k (no float-to-int conversion, which the compiled loop saturates)
    biased = lax.bitcast_convert_type(_add(k, 4503599627371519.0), jnp.int64)
    two_k = lax.bitcast_convert_type(lax.shift_left(lax.bitwise_and(biased, np.int64(0x7FF)), np.int64(52)), jnp.float64)
    den_r = _add(_sub(2.0, r), s)
    small = lax.lt(a, 0.625)
    q = _div(_select(small, _horner(z, _TANH_P[::-1]), _mul(2.0, den_r)),
             _select(small, _horner(z, _TANH_Q[::-1] + (1.0,)), _add(_mul(two_k, _add(_add(2.0, r), s)), den_r)))
    large = _sub(1.0, q)
    return _select(small, _add(x, _mul(_mul(x, z), q)), _select(lax.lt(x, 0.0), _neg(large), large))


_TWO_PI = 6.283185307179586


def wrapped_abs(a):
    """|a| wrapped to [0, pi]: the angle between two headings a apart, |atan2(sin a, cos a)| without either."""
    return jnp.abs(a - _TWO_PI * jnp.round(a * (1.0 / _TWO_PI)))


def _chebyshev(x, lo, hi, coeffs):
    """sum_k c_k T_k(t), t = x mapped from [lo, hi] to [-1, 1] (Clenshaw's recurrence; c_0 already halved)."""
    t = _mul(_sub(x, 0.5 * (hi + lo)), 2.0 / (hi - lo))
    t2 = _add(t, t)
    b1, b2 = coeffs[-1], 0.0
    for c in reversed(coeffs[1:-1]):
        b1, b2 = _sub(_add(c, _mul(t2, b1)), b2), b1
    return _sub(_add(coeffs[0], _mul(t, b1)), b2)


def _log(x):
    """log(x) for positive normal doubles (fdlibm's method, within 1 ulp): x = 2^k (1 + f) with 1 + f in
    [sqrt(2)/2, sqrt(2)), taken apart with integer operations on x's bits (no library call: it vectorises)."""
    i = _add(lax.bitcast_convert_type(x, jnp.int64), np.int64((0x3FF00000 - 0x3FE6A09E) << 32))
    k = lax.convert_element_type(_sub(lax.shift_right_arithmetic(i, np.int64(52)), np.int64(0x3FF)), jnp.float64)
    m = lax.bitcast_convert_type(_add(lax.bitwise_and(i, np.int64(0x000FFFFFFFFFFFFF)), np.int64(0x3FE6A09E << 32)),
                                 jnp.float64)
    f = _sub(m, 1.0)
    hfsq = _mul(0.5, _mul(f, f))
    s = _div(f, _add(2.0, f))
    z = _mul(s, s)
    w = _mul(z, z)
    t1 = _mul(w, _add(_LG[1], _mul(w, _add(_LG[3], _mul(w, _LG[5])))))
    t2 = _mul(z, _add(_LG[0], _mul(w, _add(_LG[2], _mul(w, _add(_LG[4], _mul(w, _LG[6])))))))
    r = _add(t2, t1)
    return _add(_add(_sub(_add(_mul(s, _add(hfsq, r)), _mul(k, _LN2_LO)), hfsq), f), _mul(k, _LN2_HI))


@jax.custom_jvp
def erfinv(x):
    """The inverse error function in float64, polynomial (vectorises); within 5 ulp of SciPy's on (-1, 1).

    w = -log((1 - |x|)(1 + |x|)) (log by :func:`_log`), exact enough up to |x| = 1 - 2^-53 (XLA's ``erf_inv`` takes log1p(-x^2), and
    is up to 1e-10 off beyond |x| = 0.998); then erfinv(x) = x P(w) for w < 6.25 (|x| < 0.998), else
    +-Q(sqrt w), P and Q Chebyshev series (``_ERFINV_*``). +-inf at +-1, NaN outside [-1, 1].

    Where every x has w < 6.25 (a draw has that 99.8 % of the time) only x P(w) runs, else
    :func:`rare_erfinv_anywhere`: branched and batched as :func:`tanh_each` is.
    """
    x = jnp.asarray(x, dtype=float)
    a = lax.abs(x)
    w = _neg(_log(_mul(_sub(1.0, a), _add(1.0, a))))  # (1 - a)(1 + a) >= 2^-52 for |x| < 1: a normal double
    return _erfinv_branches(x, w)


@custom_vmap
def _erfinv_branches(x, w):
    if not branch_pays():
        return rare_erfinv_anywhere(x, w)
    return lax.cond(jnp.all(lax.lt(w, 6.25)), _erfinv_central, rare_erfinv_anywhere, x, w)


@_erfinv_branches.def_vmap
def _erfinv_batched(axis_size, in_batched, x, w):
    """A batched cond computes both branches and selects: compute the one that serves every x instead."""
    return rare_erfinv_anywhere(x, w), in_batched[0] or in_batched[1]


def _erfinv_central(x, w):
    return _mul(x, _chebyshev(w, 0.0, 6.25, _ERFINV_W))


def rare_erfinv_anywhere(x, w):
    """erfinv(x) for every x, given w = -log(1 - x^2): x P(w), the tails +-Q(sqrt w), +-inf at +-1, NaN beyond."""
    a = lax.abs(x)
    s = lax.sqrt(w)
    tail = _select(lax.lt(s, 4.0), _chebyshev(s, 2.5, 4.0, _ERFINV_S1), _chebyshev(s, 4.0, 6.125, _ERFINV_S2))
    y = _select(lax.lt(w, 6.25), _erfinv_central(x, w), _select(lax.lt(x, 0.0), _neg(tail), tail))
    y = _select(lax.eq(a, 1.0), _mul(x, jnp.inf), y)
    return _select(lax.le(a, 1.0), y, jnp.nan)  # |x| > 1 or NaN


@erfinv.defjvp
def _erfinv_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    y = erfinv(x)
    return y, _mul(_mul(0.886226925452758, jnp.exp(_mul(y, y))), dx)  # d erfinv / dx = sqrt(pi)/2 exp(y^2)


_SQRT2 = 1.4142135623730951


def normal(key, shape=()):
    """Standard normal draws: ``jax.random.normal``'s uniform on (-1, 1) from the same bits, through :func:`erfinv`.

    The same numbers as ``jax.random.normal(key, shape)`` to rounding: within 1e-14 of their size inside three
    standard deviations, 1e-10 beyond, where XLA's ``erf_inv`` is the inexact one. Its operations are ones the
    generated C loop translates (sosmc.sim.native), so a loop with noise or a wandering current runs there too.
    """
    u = jax.random.uniform(key, shape, jnp.float64, minval=jnp.nextafter(-1.0, 0.0), maxval=1.0)
    return _mul(_SQRT2, erfinv(u))


__all__ = ["sincos", "sin", "cos", "tan", "tanh", "tanh_each", "wrapped_abs", "erfinv", "normal", "branch_pays",
           "EXACT_REDUCTION"]
