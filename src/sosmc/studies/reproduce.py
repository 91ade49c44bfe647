"""``sosmc reproduce``: the paper's five scenarios with SMC and SOSMC, the costate ablation,
a run at the authors' step h = 0.1 s, summary.json, Figs. 3-10 and the report."""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

import numpy as np

from .._version import __version__
from ..sim.loop import closed_loop
from ..sim.metrics import METRICS, effort_improvement
from ..io.scenarios import PAPER_SCENARIOS, load_scenario
from ..errors import ConfigError
from ..io.files import atomic_write_text
from .run import AUTHORS_DT, Plan, execute, plan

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


def scenario_block(scn, smc, sosmc, effort_cut: float = 1.0) -> dict:
    """One scenario's comparison (the schema of both ``scenarios`` and ``authors_numerics`` in summary.json)."""
    E0 = smc.metrics["effort"]
    late = [float(r.outcome.metrics["effort_late"]) for r in (smc, sosmc)]
    return {
        "t_final": scn.t_final,
        "dt": smc.dt,
        "numerics": smc.scenario.numerics,
        "smc": _entry(smc),
        "sosmc": _entry(sosmc),
        "effort_improvement_pct": effort_improvement(E0, sosmc.metrics["effort"]),
        # Eq. 27 over the samples with t >= 1 s, and how much of SMC's sum its largest single sample holds
        "effort_improvement_after_1s_pct": effort_improvement(late[0], late[1]),
        "first_sample_share_pct": 100.0 * float(smc.outcome.metrics["effort_peak"]) / E0,
        "paper": dict(scn.paper),
        "effort_by_input": {"inputs": list(scn.vehicle.inputs),
                            "smc": [float(v) for v in smc.effort_input],
                            "sosmc": [float(v) for v in sosmc.effort_input],
                            "delta": [float(v) for v in np.asarray(scn.controller("sosmc").delta)]},
    }


def force_series(run) -> dict:
    """The recorded forces and cumulative effort of one run (for the numerics figures)."""
    rec = run.outcome.records
    t = np.arange(np.asarray(rec["f"]).shape[0]) * run.dt * run.record_every
    return dict(t=t, f=np.asarray(rec["f"]), effort_cum=np.asarray(rec["effort_cum"]), effort=run.metrics["effort"],
                inputs=list(run.scenario.vehicle.inputs), dt=run.dt, numerics=run.scenario.numerics)


def _signature(p: Plan):
    """What decides a compilation: the static settings, the structure and shapes of the inputs and their zeros."""
    return closed_loop.key(*p.args, **p.kwargs)


def _jobs(scn, coarse_dt: float, authors: bool = True) -> dict:
    """Every simulation one scenario needs: label -> keyword arguments of :func:`simulate`."""
    rec = _record_every(scn)
    jobs = {"smc": dict(controller="smc", record_every=rec),
            scn.gains.costate: dict(controller="sosmc", record_every=rec)}
    for mode in ("windowed", "receding", "none"):
        jobs.setdefault(mode, dict(controller="sosmc", costate=mode, record=mode != "none", record_every=rec))
    if coarse_dt and coarse_dt != scn.dt:
        jobs["coarse_smc"] = dict(controller="smc", dt=coarse_dt, record=False)
        jobs["coarse_sosmc"] = dict(controller="sosmc", dt=coarse_dt, record=False)
    if authors:  # the authors' Simulink numerics (ode5 at 0.1 s, Derivative-block feed-forward), every sample logged
        jobs["authors_smc"] = dict(controller="smc", numerics="authors")
        jobs["authors_sosmc"] = dict(controller="sosmc", numerics="authors")
    return jobs


REPRODUCE_NUMERICS = ("both", "exact")


def reproduce(out: str | Path = "results", *, scenarios=PAPER_SCENARIOS, progress: Callable | None = None,
              coarse_dt: float = 0.1, figures: bool = True, workers: int = 2, numerics: str = "both") -> dict:
    """Run everything, write ``out/summary.json``, ``out/figures/*.png``, ``out/report.md`` and ``out/report.html``.

    ``numerics``: ``both`` (the exact loop, block ``scenarios``, and the authors' numerics, block
    ``authors_numerics``) or ``exact`` (the exact loop only; faster). The distinct configurations
    are compiled on ``workers`` threads first, then the runs execute. ``progress(done, total,
    label)`` is called as each step finishes.
    """
    if numerics not in REPRODUCE_NUMERICS:
        raise ConfigError(f"unknown numerics '{numerics}' for reproduce; choose one of {', '.join(REPRODUCE_NUMERICS)}")
    authors = numerics == "both"
    from ..io.report import write_report

    out = Path(out)
    tell = progress or (lambda _done, _total, _label: None)
    start = time.perf_counter()
    loaded = {name: load_scenario(name) for name in scenarios}
    plans = {(name, label): plan(scn, **kw) for name, scn in loaded.items() for label, kw in _jobs(scn, coarse_dt, authors).items()}
    total = 2 * len(plans) + 2
    done = 0
    # XLA compiles outside the GIL, so the distinct configurations compile in parallel; runs are
    # then executed one at a time (concurrent executions on the CPU client can starve each other).
    distinct = {}
    for key, p in plans.items():
        distinct.setdefault(_signature(p), key)
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        futures = {pool.submit(plans[key].compile): key for key in distinct.values()}
        for fut in as_completed(futures):
            fut.result()
            done += 1
            tell(done, total, "compiled " + " ".join(futures[fut]))
    except BaseException:  # a Ctrl-C or a failure: stop now, not after the compiles under way (~20 s)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    done = len(plans)
    runs: dict = {}
    for key, p in plans.items():
        runs[key] = execute(p)
        done += 1
        tell(done, total, "ran " + " ".join(key))

    first = loaded[scenarios[0]]
    summary: dict = {"sosmc_version": __version__,
                     "settings": {"dt": first.dt, "costate": first.gains.costate, "uncertainty": first.uncertainty,
                                  "authors_numerics": {"dt": AUTHORS_DT, "integrator": "ode5 (Dormand-Prince, 6 stages)",
                                                       "control": "evaluated at every stage",
                                                       "feedforward": "emulated Simulink Derivative blocks",
                                                       "effort": "h * sum over the N + 1 logged samples"}},
                     "scenarios": {}}
    if authors:
        summary["authors_numerics"] = {}
    else:
        del summary["settings"]["authors_numerics"]
    ablation: dict = {}
    extras: dict = {}
    datasets: dict = {}
    series: dict = {}
    for name, scn in loaded.items():
        smc, sosmc = runs[name, "smc"], runs[name, scn.gains.costate]
        E0 = smc.metrics["effort"]
        summary["scenarios"][name] = scenario_block(scn, smc, sosmc)
        if authors:
            a_smc, a_sos = runs[name, "authors_smc"], runs[name, "authors_sosmc"]
            summary["authors_numerics"][name] = scenario_block(scn, a_smc, a_sos)
            series[name] = {"exact": {"smc": force_series(smc), "sosmc": force_series(sosmc)},
                            "authors": {"smc": force_series(a_smc), "sosmc": force_series(a_sos)}}
        ablation[name] = {
            mode: dict(effort=r.metrics["effort"], improvement=effort_improvement(E0, r.metrics["effort"]),
                       path_avg=r.metrics["path_error_avg_mm"], path_max=r.metrics["path_error_max_mm"],
                       costate_share=costate_share(r) if r.outcome.records is not None else 0.0)
            for mode in ("windowed", "receding", "none") for r in [runs[name, mode]]
        }
        if (name, "coarse_smc") in runs:
            c_smc, c_sos = runs[name, "coarse_smc"], runs[name, "coarse_sosmc"]
            extras[name] = dict(dt=c_smc.dt, improvement=effort_improvement(c_smc.metrics["effort"],
                                                                           c_sos.metrics["effort"]),
                                smc=c_smc.metrics, sosmc=c_sos.metrics)
        if figures:
            datasets[name] = (smc.dataset(), sosmc.dataset())
    summary["ablation"] = ablation
    summary["coarse_step"] = extras
    out.mkdir(parents=True, exist_ok=True)
    figure_files = []
    if figures:
        from ..io.figures import numerics_figures, paper_figures

        figure_files = paper_figures(datasets, out / "figures")
        if series:
            figure_files += numerics_figures(series, out / "figures")
        tell(len(plans) * 2 + 1, total, "figures")
    summary["wall_time_s"] = time.perf_counter() - start
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    write_report(out, summary, ablation, extras, figure_files)
    tell(total, total, "report")
    return summary
