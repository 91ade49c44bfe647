"""The files of a frontier study: the figure per scenario, the Parquet table and ``report.md``.

Duck-typed on :class:`sosmc.studies.frontier.FrontierResult` (``scenario``, ``table``, ``optima``,
``gaps``) and its delta tunings (``target_mm``, ``result``, ``error``); io never imports studies.
"""

from __future__ import annotations

import numpy as np

from .files import atomic_write
from .summaries import optimum_lines, tune_lines

STYLE = {"smc": ("tab:red", "o"), "sosmc_windowed": ("tab:blue", "s"), "sosmc_receding": ("tab:cyan", "^"),
         "sosmc_none": ("tab:purple", "v"), "optimal": ("black", "D"), "optimal_nominal": ("gray", "x"),
         "smc_nominal": ("salmon", "."), "sosmc_windowed_nominal": ("lightblue", ".")}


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
            name = {"smc": "SMC (λ scale)", "optimal": "optimum on plant (Q/U)",
                    "optimal_nominal": "optimum, nominal open loop", "smc_nominal": "SMC, nominal plant",
                    "sosmc_windowed_nominal": "SOSMC windowed, nominal plant"}.get(
                fam, f"SOSMC {fam[6:]} (δ scale)")
            ax.plot(sub[col], sub.effort, marker=marker, color=colour, label=name, lw=1.2, ms=5)
            one = sub[np.isclose(sub.scale, 1.0)]
            if len(one) and fam in ("smc", "sosmc_windowed"):
                ax.plot(one[col], one.effort, marker="*", color=colour, ms=15, ls="none")
        ax.set_xlabel(label)
        ax.set_ylabel("effort (N² s)")
        if (tab[col].dropna() > 0).all():
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{res.scenario}: energy-accuracy frontier (stars: the paper's gains)")
    handles, labels = axes[0].get_legend_handles_labels()  # the same families on every panel: one key for all
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False)
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def write_table(res_list, path) -> None:
    """The tables of several frontiers as one Parquet file."""
    import pandas as pd

    tab = pd.concat([r.table for r in res_list], ignore_index=True)
    atomic_write(path, lambda p: tab.to_parquet(p, index=False))


def report_markdown(results, tunes: dict) -> str:
    """DIR/report.md: frontier figures, efficiency gaps, the optima's convergence, tuned vs paper delta.

    ``tunes``: scenario name -> its delta tuning (``target_mm``, ``result`` or None, ``error`` or None).
    """
    lines = ["# How good is SOSMC? Optimal reference, frontiers and delta tuning", "",
             "Effort is ∫ f'f dt (N² s, Eq. 27's integrand); all SMC/SOSMC/optimum-on-plant points run on the "
             "scenario's uncertain plant. SMC/SOSMC sweeps at the step given in the table (`dt`), the optimum at "
             "its own `dt` (RK4 step = force grid). RMS path error is computed from the recorded states.", "",
             "The *efficiency gap* is SOSMC's effort divided by the optimal effort at the same RMS path error, "
             "interpolated log-log on the optimum-on-plant frontier (n/a outside its range). Each optimum is solved "
             "by DDP (unless stated) and its convergence is listed below (|dJ/df| by the exact discrete adjoint, "
             "Newton decrement); an optimum with `converged: False` over-estimates the least effort, and a gap "
             "against it is only a lower bound. A converged optimum is still a local one (nonconvex problem).", ""]
    for res in results:
        tab = res.table
        lines += [f"## {res.scenario}", "", f"![frontier](frontier_{res.scenario}.png)", "",
                  "| family | efficiency gap at the paper's δ |", "|---|---|"]
        for fam, g in res.gaps.items():
            lines.append(f"| {fam} | {g:.3f} |" if np.isfinite(g) else f"| {fam} | n/a (outside frontier) |")
        lines += ["", "| family | scale | effort (N² s) | RMS path (mm) | avg path (mm) | max path (mm) | "
                  "avg yaw (deg) | gap |", "|---|---|---|---|---|---|---|---|"]
        for r in tab.itertuples():
            gap = getattr(r, "efficiency_gap", np.nan)
            lines.append(f"| {r.family} | {r.scale:g} | {r.effort:.6g} | {r.path_error_rms_mm:.2f} | "
                         f"{r.path_error_avg_mm:.2f} | {r.path_error_max_mm:.1f} | {r.yaw_error_avg_deg:.3f} | "
                         + (f"{gap:.3f} |" if np.isfinite(gap) else "– |"))
        lines += ["", "Optima (SPEC §7):", "", "```"]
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
