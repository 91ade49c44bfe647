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


def _horner(z, coeffs):
    out = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        out = c + z * out
    return out


def _two_sum(a, b):
    """(s, e) with s = fl(a + b) and a + b = s + e exactly (Knuth)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def _reduce(x):
    """(n, r, r_lo): x = n pi/2 + r + r_lo, |r| <= ~pi/4, r + r_lo a double-double."""
    n = jnp.round(x * _INV_PIO2)
    t = x - n * _PIO2_1  # exact: n * _PIO2_1 has <= 53 bits and t is within a factor 2 of x (Sterbenz)
    hi, lo = _two_sum(t, -(n * _PIO2_2))
    lo = lo - (n * _PIO2_3 + n * _PIO2_3T)
    r = hi + lo
    return n, r, lo - (r - hi)


def _kernel_sin(x, y):
    z = x * x
    v = z * x
    r = _horner(z, _S[1:])
    return x - ((z * (0.5 * y - v * r) - y) - v * _S[0])


def _kernel_cos(x, y):
    z = x * x
    r = z * _horner(z, _C)
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + (z * r - x * y))


def _sincos(x):
    x = jnp.asarray(x, dtype=float)
    n, r, r_lo = _reduce(x)
    s, c = _kernel_sin(r, r_lo), _kernel_cos(r, r_lo)
    q = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4 in {0, 1, 2, 3}
    odd = (q == 1.0) | (q == 3.0)
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    return jnp.where(q >= 2.0, -sin, sin), jnp.where((q == 1.0) | (q == 2.0), -cos, cos)


@jax.custom_jvp
def sin(x):
    """sin(x) in float64, polynomial (vectorises); within 1 ulp for |x| < EXACT_REDUCTION."""
    return _sincos(x)[0]


@jax.custom_jvp
def cos(x):
    """cos(x) in float64, polynomial (vectorises); within 1 ulp for |x| < EXACT_REDUCTION."""
    return _sincos(x)[1]


@sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return sin(x), cos(x) * dx  # the functions themselves: derivatives of any order stay analytic


@cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return cos(x), -sin(x) * dx


def tan(x):
    """tan(x) = sin(x) / cos(x), within 3 ulp."""
    return sin(x) / cos(x)


@jax.custom_jvp
def tanh(x):
    """tanh(x) in float64, polynomial and rational with one division (vectorises); within 2 ulp.

    |x| < 0.625: x + x z P(z)/Q(z). Else 1 - 2/(e^y + 1) with y = 2|x| = k ln2 + r (fdlibm's
    reduction) and e^r = (2 + r + s)/(2 - r + s), s = r^2 R(r^2) (fdlibm's minimax), i.e.
    1 - 2 D / (2^k N + D). Both branches are a quotient, so one division serves either.
    """
    x = jnp.asarray(x, dtype=float)
    a = jnp.abs(x)
    z = x * x
    y = 2.0 * jnp.minimum(a, 22.0)  # beyond 22, 1 - tanh < 2^-62: the quotient rounds 1 - q to 1
    k = jnp.round(y * _INV_LN2)
    r = (y - k * _LN2_HI) - k * _LN2_LO  # exact head for the small k here
    t = r * r
    s = t * _horner(t, _E)
    two_k = jax.lax.bitcast_convert_type((k.astype(jnp.int64) + 1023) << 52, jnp.float64)
    den_r = 2.0 - r + s
    small = a < 0.625
    q = (jnp.where(small, _horner(z, _TANH_P[::-1]), 2.0 * den_r)
         / jnp.where(small, _horner(z, _TANH_Q[::-1] + (1.0,)), two_k * (2.0 + r + s) + den_r))
    large = 1.0 - q
    return jnp.where(small, x + x * z * q, jnp.where(x < 0, -large, large))


@tanh.defjvp
def _tanh_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    t = tanh(x)
    return t, (1.0 - t * t) * dx


_TWO_PI = 6.283185307179586


def wrapped_abs(a):
    """|a| wrapped to [0, pi]: the angle between two headings a apart, |atan2(sin a, cos a)| without either."""
    return jnp.abs(a - _TWO_PI * jnp.round(a * (1.0 / _TWO_PI)))


__all__ = ["sin", "cos", "tan", "tanh", "wrapped_abs", "EXACT_REDUCTION"]
