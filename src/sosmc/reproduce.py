"""``sosmc reproduce``: the paper's five scenarios with SMC and SOSMC, the costate ablation,
a run at the authors' step h = 0.1 s, summary.json, Figs. 3-10 and the report."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .metrics import METRICS, effort_improvement
from .scenario import PAPER_SCENARIOS, atomic_write_text, load_scenario
from .simulate import simulate

FIGURE_RECORD_DT = 0.05  # s between recorded samples for the figures (metrics use every step)


def _record_every(scn) -> int:
    k = max(1, int(round(FIGURE_RECORD_DT / scn.dt)))
    while scn.n_steps % k:
        k -= 1
    return k


def costate_share(run) -> float:
    """rms of the costate part of the SOSMC step, delta (.) B'M^-T P1, relative to rms of f_SOSMC."""
    scn = run.scenario
    ctrl = scn.controller("sosmc", run.costate)
    P = np.asarray(run.outcome.records["P"])
    n = scn.vehicle.n_free
    part = np.asarray(ctrl.delta) * (P[:, :n] @ np.asarray(ctrl.Minv) @ np.asarray(scn.vehicle.B_r))
    f = np.asarray(run.outcome.records["f"])
    return float(np.sqrt((part**2).sum(-1).mean()) / np.sqrt((f**2).sum(-1).mean()))


def _entry(run) -> dict:
    d = {k: run.metrics[k] for k in METRICS}
    d["final_eta"] = [float(v) for v in run.final_eta]
    return d


def reproduce(out: str | Path = "results", *, scenarios=PAPER_SCENARIOS, progress: Callable | None = None,
              coarse_dt: float = 0.1, figures: bool = True) -> dict:
    """Run everything, write ``out/summary.json``, ``out/figures/*.png``, ``out/report.md`` and ``out/report.html``.

    ``progress(description)`` is called before each simulation and once at the end with ``None``.
    """
    from .report.figures import paper_figures
    from .report.report import write_report

    out = Path(out)
    tell = progress or (lambda _msg: None)
    start = time.perf_counter()
    summary: dict = {"sosmc_version": __version__, "settings": {}, "scenarios": {}}
    ablation: dict = {}
    datasets: dict = {}
    extras: dict = {}
    for name in scenarios:
        scn = load_scenario(name)
        if not summary["settings"]:
            summary["settings"] = {"dt": scn.dt, "costate": scn.gains.costate, "uncertainty": scn.uncertainty}
        rec = _record_every(scn)
        tell(f"{name}: SMC")
        smc = simulate(scn, "smc", record_every=rec)
        tell(f"{name}: SOSMC ({scn.gains.costate})")
        sosmc = simulate(scn, "sosmc", record_every=rec)
        E0 = smc.metrics["effort"]
        entry = {
            "t_final": scn.t_final,
            "smc": _entry(smc),
            "sosmc": _entry(sosmc),
            "effort_improvement_pct": effort_improvement(E0, sosmc.metrics["effort"]),
            "paper": dict(scn.paper),
        }
        summary["scenarios"][name] = entry
        datasets[name] = (smc.dataset(), sosmc.dataset())
        rows = {scn.gains.costate: dict(effort=sosmc.metrics["effort"], improvement=entry["effort_improvement_pct"],
                                        path_avg=sosmc.metrics["path_error_avg_mm"],
                                        path_max=sosmc.metrics["path_error_max_mm"],
                                        costate_share=costate_share(sosmc))}
        for mode in ("windowed", "receding", "none"):
            if mode in rows:
                continue
            tell(f"{name}: SOSMC ({mode} costate)")
            r = simulate(scn, "sosmc", costate=mode, record=mode != "none", record_every=rec)
            rows[mode] = dict(effort=r.metrics["effort"], improvement=effort_improvement(E0, r.metrics["effort"]),
                              path_avg=r.metrics["path_error_avg_mm"], path_max=r.metrics["path_error_max_mm"],
                              costate_share=costate_share(r) if mode != "none" else 0.0)
        ablation[name] = {k: rows[k] for k in ("windowed", "receding", "none")}
        if coarse_dt and coarse_dt != scn.dt:
            tell(f"{name}: SMC and SOSMC at h = {coarse_dt:g} s")
            c_smc = simulate(scn, "smc", dt=coarse_dt, record=False)
            c_sos = simulate(scn, "sosmc", dt=coarse_dt, record=False)
            extras[name] = dict(dt=coarse_dt, improvement=effort_improvement(c_smc.metrics["effort"],
                                                                             c_sos.metrics["effort"]),
                                smc=c_smc.metrics, sosmc=c_sos.metrics)
        entry["effort_by_input"] = {"inputs": list(scn.vehicle.inputs),
                                    "smc": [float(v) for v in smc.effort_input],
                                    "sosmc": [float(v) for v in sosmc.effort_input],
                                    "delta": [float(v) for v in np.asarray(scn.controller("sosmc").delta)]}
    summary["ablation"] = ablation
    summary["coarse_step"] = extras
    summary["wall_time_s"] = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    figure_files = []
    if figures:
        tell("figures")
        figure_files = paper_figures(datasets, out / "figures")
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    tell("report")
    write_report(out, summary, ablation, extras, figure_files)
    tell(None)
    return summary
