"""The files of a frontier study: the figure per scenario, the Parquet table and ``report.md``.

Duck-typed on :class:`sosmc.studies.frontier.FrontierResult` (``scenario``, ``table``, ``optima``,
``gaps``) and its delta tunings (``target_mm``, ``result``, ``error``); io never imports studies.
"""

from __future__ import annotations

import numpy as np

from .files import atomic_write
from .summaries import optimum_lines, tune_lines
from .tables import TEXT, write_parquet

STYLE = {"smc": ("tab:red", "o"), "sosmc_windowed": ("tab:blue", "s"), "sosmc_receding": ("tab:cyan", "^"),
         "sosmc_none": ("tab:purple", "v"), "optimal": ("black", "D"), "optimal_nominal": ("gray", "x"),
         "smc_nominal": ("salmon", "."), "sosmc_windowed_nominal": ("lightblue", "."), "pid": ("tab:green", "P"),
         "pid_nominal": ("lightgreen", "."), "nmpc": ("tab:orange", "h"), "nmpc_nominal": ("navajowhite", ".")}
NAMES = {"smc": "SMC (λ scale)", "optimal": "optimum on plant (Q/U)", "optimal_nominal": "optimum, nominal open loop",
         "smc_nominal": "SMC, nominal plant", "sosmc_windowed_nominal": "SOSMC windowed, nominal plant",
         "pid": "PID (bandwidth scale)", "pid_nominal": "PID, nominal plant", "nmpc": "NMPC (Q/U scale)",
         "nmpc_nominal": "NMPC, nominal plant"}
STARRED = ("smc", "sosmc_windowed", "pid", "nmpc")  # the operating point (scale 1) marked on the figure


def figure(res, path) -> None:
    """Effort against RMS path error, max path error and average yaw error; written atomically (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401

    tab = res.table
    metrics = [("path_error_rms_mm", "RMS path error (mm)"), ("path_error_max_mm", "max path error (mm)"),
               ("yaw_error_avg_deg", "average yaw error (deg)")]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), layout="constrained")
    for ax, (col, label) in zip(axes, metrics):
        for fam, (colour, marker) in STYLE.items():
            sub = tab[tab.family == fam].sort_values("scale")
            if not len(sub):
                continue
            name = NAMES.get(fam, f"SOSMC {fam[6:]} (δ scale)")
            ax.plot(sub[col], sub.effort, marker=marker, color=colour, label=name, lw=1.2, ms=5)
            one = sub[np.isclose(sub.scale, 1.0)]
            if len(one) and fam in STARRED:
                ax.plot(one[col], one.effort, marker="*", color=colour, ms=15, ls="none")
        ax.set_xlabel(label)
        ax.set_ylabel("effort (N² s)")
        if (tab[col].dropna() > 0).all():
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{res.scenario}: energy-accuracy frontier (stars: the paper's gains, PID's default bandwidth)")
    handles, labels = axes[0].get_legend_handles_labels()  # the same families on every panel: one key for all
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False)
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


_OPT = " (optimal rows; NaN elsewhere)"
FIELDS = {
    "scenario": (TEXT, "scenario name"),
    "family": (TEXT, "point family: smc (SMC, lambda scaled), sosmc_<costate> (SOSMC, delta scaled), pid (PID, "
                     "bandwidth scaled), nmpc (NMPC, Q against U), optimal (the "
                     "open-loop optimum tracked on the plant with SMC feedback), optimal_nominal (the optimum's own "
                     "trajectory on the nominal vehicle); *_nominal: on the nominal plant"),
    "scale": ("1", "factor on the family's gain: lambda (smc*), delta (sosmc*), bandwidth (pid*), Q against U "
                   "(nmpc*, optimal*)"),
    "plant": (TEXT, "plant the point ran on: scenario (the scenario's uncertainty) or none (the nominal vehicle)"),
    "effort": ("N2 s", "control effort: integral of f'f dt (each input in its SI number, N or N m)"),
    "mechanical_work_J": ("J", "mechanical work: integral of |f' B' nu| dt"),
    "path_error_rms_mm": ("mm", "RMS path error |p - p_d|"),
    "path_error_avg_mm": ("mm", "time-average path error"),
    "path_error_max_mm": ("mm", "maximum path error"),
    "yaw_error_avg_deg": ("degree", "time-average yaw error |psi - psi_d| (wrapped)"),
    "yaw_error_max_deg": ("degree", "maximum yaw error |psi - psi_d| (wrapped)"),
    "failed": ("1", "true if the run diverged (its metrics are NaN)"),
    "dt": ("s", "integration step of the point (RK4; for the optimum also its input grid)"),
    "J": ("N2 s", "cost J = integral of (f'Uf + e'Qe)/2 dt of the optimum on the nominal vehicle" + _OPT),
    "J_smc": ("N2 s", "J of the SMC input history the optimiser started from" + _OPT),
    "grad_norm": ("N s", "|dJ/dF| at the optimum by the exact discrete adjoint" + _OPT),
    "grad_norm0": ("N s", "|dJ/dF| at the SMC input history" + _OPT),
    "grad_norm_v": ("N s", "|dJ/dv| at the optimum in the SMC-stabilised coordinates f = v + f_SMC(x)" + _OPT),
    "grad_norm_v0": ("N s", "|dJ/dv| at the SMC input history" + _OPT),
    "decrement": ("N2 s", "Newton decrement at the returned point (DDP; NaN for L-BFGS)" + _OPT),
    "method": (TEXT, "optimiser: ddp or lbfgs" + _OPT),
    "iterations": ("1", "optimiser iterations" + _OPT),
    "converged": ("1", "true if the optimiser met its tolerance" + _OPT),
    "solver_wall_s": ("s", "optimiser wall time" + _OPT),
    "efficiency_gap": ("1", "effort over the optimal effort at the same RMS path error, interpolated log-log on the "
                            "optimum-on-plant frontier (controller rows; NaN outside its range)"),
}


def write_table(res_list, path) -> None:
    """The tables of several frontiers as one Parquet file, each column with its units and description."""
    import pandas as pd

    tab = pd.concat([r.table for r in res_list], ignore_index=True)
    write_parquet(tab, path, FIELDS)


def report_markdown(results, tunes: dict) -> str:
    """DIR/report.md: frontier figures, efficiency gaps, the optima's convergence, tuned vs paper delta.

    ``tunes``: scenario name -> its delta tuning (``target_mm``, ``result`` or None, ``error`` or None).
    """
    lines = ["# How good is SOSMC? Optimal reference, frontiers and delta tuning", "",
             "Effort is ∫ f'f dt (N² s, Eq. 27's integrand); all SMC/SOSMC/optimum-on-plant points run on the "
             "scenario's uncertain plant. SMC/SOSMC sweeps at the step given in the table (`dt`), the optimum at "
             "its own `dt` (RK4 step = force grid). RMS path error is computed from the recorded states.", "",
             "The *efficiency gap* is a controller's effort divided by the optimal effort at the same RMS path error, "
             "interpolated log-log on the optimum-on-plant frontier (n/a outside its range). Each optimum is solved "
             "by DDP (unless stated) and its convergence is listed below (|dJ/df| by the exact discrete adjoint, "
             "Newton decrement); an optimum with `converged: False` over-estimates the least effort, and a gap "
             "against it is only a lower bound. A converged optimum is still a local one (nonconvex problem).", ""]
    for res in results:
        tab = res.table
        lines += [f"## {res.scenario}", "", f"![frontier](frontier_{res.scenario}.png)", "",
                  "| family | efficiency gap at the operating point (scale 1: the paper's δ, λ; PID's default "
                  "bandwidth) |", "|---|---|"]
        for fam, g in res.gaps.items():
            lines.append(f"| {fam} | {g:.3f} |" if np.isfinite(g) else f"| {fam} | n/a (outside frontier) |")
        lines += ["", "| family | scale | effort (N² s) | RMS path (mm) | avg path (mm) | max path (mm) | "
                  "avg yaw (deg) | gap |", "|---|---|---|---|---|---|---|---|"]
        for r in tab.itertuples():
            gap = getattr(r, "efficiency_gap", np.nan)
            lines.append(f"| {r.family} | {r.scale:g} | {r.effort:.6g} | {r.path_error_rms_mm:.2f} | "
                         f"{r.path_error_avg_mm:.2f} | {r.path_error_max_mm:.1f} | {r.yaw_error_avg_deg:.3f} | "
                         + (f"{gap:.3f} |" if np.isfinite(gap) else "– |"))
        lines += ["", "Optima:", "", "```"]
        for o in res.optima:
            lines += optimum_lines(o)
        lines += ["```", ""]
        if res.scenario in tunes:
            tuning = tunes[res.scenario]
            lines += [f"δ tuned for the paper-δ SOSMC's average path error ({tuning.target_mm:.2f} mm, fresh run at "
                      "the scenario's step):", "", "```"]
            lines += tune_lines(tuning.result) if tuning.result is not None else [f"  {tuning.error}"]
            lines += ["```", ""]
    return "\n".join(lines) + "\n"
