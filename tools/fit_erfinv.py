"""Fit the Chebyshev series of ``sosmc.model.elementary.erfinv`` (prints the three coefficient tuples).

Run ``pip install mpmath && python tools/fit_erfinv.py``; mpmath is needed here only, not by the package.

- central, w = -log(1 - x^2) in [0, 6.25] (|x| < 0.998): erfinv(x) / x as a series in w;
- tails, s = sqrt(w) in [2.5, 4] and [4, 6.125] (up to |x| = 1 - 2^-53, w = 36.04): erfinv(x) in s.

Each series is Chebyshev interpolation at 48 nodes, computed at 50 digits, with c_0 halved (the form
``elementary._chebyshev`` sums) and cut where the next coefficient is below 3e-18 of the function.
"""

from __future__ import annotations

import mpmath as mp

mp.mp.dps = 50
NODES = 48


def chebyshev(f, lo: float, hi: float, terms: int) -> list[float]:
    lo, hi = mp.mpf(lo), mp.mpf(hi)
    t = [mp.cos(mp.pi * (j + mp.mpf(1) / 2) / NODES) for j in range(NODES)]
    fs = [f((hi - lo) / 2 * x + (hi + lo) / 2) for x in t]
    c = [2 * mp.fsum(fs[j] * mp.cos(mp.pi * k * (j + mp.mpf(1) / 2) / NODES) for j in range(NODES)) / NODES
         for k in range(terms)]
    c[0] /= 2
    return [float(x) for x in c]


def central(w):
    if w == 0:
        return mp.sqrt(mp.pi) / 2
    x = mp.sqrt(-mp.expm1(-w))
    return mp.erfinv(x) / x


def tail(s):
    return mp.erfinv(mp.sqrt(-mp.expm1(-s * s)))


if __name__ == "__main__":
    for name, f, lo, hi, terms in [("_ERFINV_W", central, 0.0, 6.25, 27), ("_ERFINV_S1", tail, 2.5, 4.0, 21),
                                   ("_ERFINV_S2", tail, 4.0, 6.125, 22)]:
        print(f"{name} = ({', '.join(repr(c) for c in chebyshev(f, lo, hi, terms))})")
