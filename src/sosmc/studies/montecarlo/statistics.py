"""Statistics of a study's table (``summary.json``)."""

from __future__ import annotations

import math

import numpy as np

from ..._version import __version__
from ...sim.metrics import METRICS
from .draws import STREAMS
from .spec import StudySpec


def describe(values) -> dict:
    """Mean, standard deviation, 5/50/95th percentiles and the 95 % confidence interval of the mean
    (Student t) of the finite values; ``n`` counts them. Undefined entries are None."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "p5": None, "p50": None, "p95": None, "ci95": [None, None]}
    mean = float(v.mean())
    std = float(v.std(ddof=1)) if n > 1 else 0.0
    p5, p50, p95 = (float(x) for x in np.percentile(v, [5, 50, 95]))
    if n > 1:
        from scipy.special import stdtrit  # Student t's quantile (scipy.stats.t.ppf's own; 0.2 s to import, not 0.9)

        half = float(stdtrit(n - 1, 0.975) * std / math.sqrt(n))
        ci = [mean - half, mean + half]
    else:
        ci = [None, None]
    return {"n": n, "mean": mean, "std": std, "p5": p5, "p50": p50, "p95": p95, "ci95": ci}


def summarize(table, spec: StudySpec) -> dict:
    """summary.json: statistics of the improvement (Eq. 27) and every metric per controller, over the runs
    that did not diverge, and the fraction of runs that diverged."""
    realism = spec.realism()
    if realism["current"] or realism["sensors"]:
        realism["streams"] = ("run i's current from fold_in(S_i, 1), its sensor noise from fold_in(S_i, 2), S_i = "
                              f"fold_in(fold_in(PRNGKey(seed), i), {STREAMS}); the scenario's own seeds are not used")
    s: dict = {"sosmc_version": __version__, "settings": spec.to_dict(), "realism": realism,
               "runs": int(len(table)), "fraction_diverged": {}, "statistics": {}}
    for k in spec.controllers:
        s["fraction_diverged"][k] = float(table[f"{k}_diverged"].mean())
    s["fraction_diverged"]["any"] = float(table["diverged"].mean())
    if "effort_improvement_pct" in table:
        s["statistics"]["effort_improvement_pct"] = describe(table["effort_improvement_pct"])
    for k in spec.controllers:
        s["statistics"][k] = {m: describe(table[f"{k}_{m}"]) for m in METRICS}
    return s
