"""What the equations ask of the controllers' gains (docs/control.md), one set of checks for a scenario's
[controller] table (one run) and for the per-run gains of a batch (:func:`sosmc.sim.batch.with_gains`).

Every gain is an array with a leading axis of runs, on the free DOFs and inputs; a gain left out is not checked.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..model.vehicle import MAGNITUDE  # lambda = 1e300 made the first step diverge

#: |M - M'| above this, relative to 1 + max |M|, is not symmetric
SYMMETRY = 1e-9
#: S1 with a condition number above this is singular
SINGULAR = 1e12


class Fault(NamedTuple):
    """The first gain that breaks a condition: its name (the controller's field), the first run and why."""

    gain: str
    run: int
    why: str


def first_fault(lam=None, gamma=None, delta=None, Q=None, U=None, S1=None, S2=None) -> Fault | None:
    """The first condition broken, in this order: lam, Q, U, S1 and S2 finite and at most MAGNITUDE in size per
    entry, lam > 0 (Eq. 11), gamma > 0 (Eq. 12), delta in [0, 1) (Eq. 26),
    Q >= 0 and U > 0 symmetric (Eq. 20), I - diag(delta) U without an eigenvalue <= 0 (Eq. 26), S1 invertible
    (Eq. 17) and S1^-1 S2 with eigenvalues of positive real part (Eq. 4); None where every run meets them."""
    for gain, bad, why in _conditions(lam, gamma, delta, Q, U, S1, S2):
        bad = np.asarray(bad).reshape(len(bad), -1).any(axis=1)
        if bad.any():
            return Fault(gain, int(np.argmax(bad)), why)
    return None


def _conditions(lam, gamma, delta, Q, U, S1, S2):
    """(gain, bad per run, why) of each condition, computed only when the ones before it hold."""
    a = {k: np.asarray(v, dtype=float) for k, v in dict(lam=lam, gamma=gamma, delta=delta, Q=Q, U=U, S1=S1,
                                                          S2=S2).items() if v is not None}
    for gain in ("lam", "Q", "U", "S1", "S2"):  # delta has its own range; gamma none: a steep tanh is a sign
        if gain in a:
            yield gain, ~(np.abs(a[gain]) <= MAGNITUDE), (f"must be at most {MAGNITUDE:g} in size per entry (check "
                                                          "its units)")
    if "lam" in a:
        yield "lam", a["lam"] <= 0, ("must be > 0 on every free DOF (a zero switching gain leaves that sliding "
                                     "variable unforced, Eq. 11)")
    if "gamma" in a:
        yield "gamma", a["gamma"] <= 0, "must be > 0 (the width of the smooth switching, Eq. 12)"
    if "delta" in a:
        yield "delta", (a["delta"] < 0) | (a["delta"] >= 1), ("must be in [0, 1) per entry: a step delta >= 1 "
                                                              "reverses the force it is meant to reduce, "
                                                              "f = (1 - delta U) f_SMC (Eq. 26)")
    square = {k: a[k] for k in ("Q", "U", "S1", "S2") if k in a and a[k].ndim == 3}
    if "Q" in square:
        yield "Q", _asymmetric(square["Q"]) | (_eigenvalues(square["Q"]).min(axis=-1) < -1e-12), (
            "must be symmetric positive semi-definite (Q >= 0: the state cost (x - x_d)' Q (x - x_d) of Eq. 20 "
            "must not reward an error)")
    if "U" in square:
        yield "U", _asymmetric(square["U"]) | (_eigenvalues(square["U"]).min(axis=-1) <= 1e-12), (
            "must be symmetric positive definite (U > 0: the input cost f' U f of Eq. 20 and the step delta U f of "
            "Eq. 26 need it)")
        if "delta" in a:
            step = np.linalg.eigvals(np.eye(square["U"].shape[-1]) - a["delta"][:, :, None] * square["U"])
            yield "delta", step.real.min(axis=-1) <= 0, ("with U: I - diag(delta) U has an eigenvalue <= 0, so the "
                                                         "step of Eq. 26 reverses the force; use a smaller delta "
                                                         "or U")
    if "S1" in square and "S2" in square:
        yield "S1", np.linalg.cond(square["S1"]) > SINGULAR, ("is singular on the free DOFs; S1 must be invertible "
                                                              "(sigma = S1 (nu - nu_d) + S2 (eta - eta_d) is solved "
                                                              "for nu, Eq. 17)")
        poles = np.linalg.eigvals(np.linalg.solve(square["S1"], square["S2"])).real.min(axis=-1)
        yield "S2", poles <= 0, ("with S1: S1^-1 S2 has an eigenvalue with real part <= 0, so on sigma = 0 the "
                                 "error eta - eta_d does not decay (Eq. 4); use S1^-1 S2 with eigenvalues > 0")


def _asymmetric(M):
    return np.abs(M - np.swapaxes(M, -1, -2)).max(axis=(-1, -2)) > SYMMETRY * (1 + np.abs(M).max(axis=(-1, -2)))


def _eigenvalues(M):
    return np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, -1, -2)))
