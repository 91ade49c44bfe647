"""sin, cos, tan and tanh in float64 as range reduction plus polynomials, for the compiled loop.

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
  +-1 beyond |x| = 22.
- Derivatives are the analytic ones (``custom_jvp``: sin' = cos, cos' = -sin, tanh' = 1 - tanh^2),
  so automatic differentiation (the costate, DDP, gradients of a study) sees the same functions.
"""

from __future__ import annotations

import jax
from jax import lax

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


@jax.custom_jvp
def tanh(x):
    """tanh(x) in float64, polynomial and rational with one division (vectorises); within 2 ulp.

    |x| < 0.625: x + x z P(z)/Q(z). Else 1 - 2/(e^y + 1) with y = 2|x| = k ln2 + r (fdlibm's
    reduction) and e^r = (2 + r + s)/(2 - r + s), s = r^2 R(r^2) (fdlibm's minimax), i.e.
    1 - 2 D / (2^k N + D). Both branches are a quotient, so one division serves either.
    """
    x = jnp.asarray(x, dtype=float)
    a = lax.abs(x)
    z = _mul(x, x)
    y = _mul(2.0, lax.min(a, 22.0))  # beyond 22, 1 - tanh < 2^-62: the quotient rounds 1 - q to 1
    k = _round(_mul(y, _INV_LN2))
    r = _sub(_sub(y, _mul(k, _LN2_HI)), _mul(k, _LN2_LO))  # exact head for the small k here
    t = _mul(r, r)
    s = _mul(t, _horner(t, _E))
    two_k = lax.bitcast_convert_type(lax.shift_left(_add(lax.convert_element_type(k, jnp.int64), 1023), 52),
                                     jnp.float64)
    den_r = _add(_sub(2.0, r), s)
    small = lax.lt(a, 0.625)
    q = _div(_select(small, _horner(z, _TANH_P[::-1]), _mul(2.0, den_r)),
             _select(small, _horner(z, _TANH_Q[::-1] + (1.0,)), _add(_mul(two_k, _add(_add(2.0, r), s)), den_r)))
    large = _sub(1.0, q)
    return _select(small, _add(x, _mul(_mul(x, z), q)), _select(lax.lt(x, 0.0), _neg(large), large))


@tanh.defjvp
def _tanh_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    t = tanh(x)
    return t, _mul(_sub(1.0, _mul(t, t)), dx)


_TWO_PI = 6.283185307179586


def wrapped_abs(a):
    """|a| wrapped to [0, pi]: the angle between two headings a apart, |atan2(sin a, cos a)| without either."""
    return jnp.abs(a - _TWO_PI * jnp.round(a * (1.0 / _TWO_PI)))


__all__ = ["sincos", "sin", "cos", "tan", "tanh", "wrapped_abs", "EXACT_REDUCTION"]
