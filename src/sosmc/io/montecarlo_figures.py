"""The figures of a Monte Carlo study (``DIR/figures/``): histograms and the effort/path-error scatter."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..sim.metrics import METRICS
from .files import atomic_write

COLORS = {"smc": "tab:red", "sosmc": "tab:blue"}


def write_figures(table, spec, folder: Path) -> list[Path]:
    """Histograms of the improvement and of the errors; SMC vs SOSMC scatter of effort against path error.

    ``table``: the study's runs (pandas); ``spec``: its settings (``scenario``, ``uncertainty``,
    ``controllers``, as :class:`sosmc.studies.montecarlo.StudySpec`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    files = []

    def save(fig, name):
        path = folder / name
        atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=110))
        plt.close(fig)
        files.append(path)

    ok = ~table["diverged"].to_numpy()
    if "effort_improvement_pct" in table:
        fig, ax = plt.subplots(figsize=(6, 4))
        v = table["effort_improvement_pct"].to_numpy()[ok]
        ax.hist(v[np.isfinite(v)], bins=40, color="tab:purple")
        ax.set_xlabel("effort improvement (Eq. 27) (%)")
        ax.set_ylabel("runs")
        ax.set_title(f"{spec.scenario}: {ok.sum()} of {len(table)} runs ({spec.uncertainty} plants)")
        fig.tight_layout()
        save(fig, "improvement_hist.png")
    keys = ["path_error_max_mm", "path_error_avg_mm", "yaw_error_max_deg", "yaw_error_avg_deg"]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6.5))
    for ax, key in zip(axes.ravel(), keys):
        vals = {k: table[f"{k}_{key}"].to_numpy() for k in spec.controllers}
        vals = {k: v[np.isfinite(v)] for k, v in vals.items()}
        every = np.concatenate(list(vals.values()))
        edges = np.histogram_bin_edges(every, bins=60) if every.size else 10  # shared bins: comparable bars
        for k, v in vals.items():
            if v.size:
                ax.hist(v, bins=edges, alpha=0.6, color=COLORS[k], label=k.upper())
        ax.set_xlabel(f"{key.rsplit('_', 1)[0].replace('_', ' ')} ({METRICS[key][0]})")
        ax.legend()
    fig.suptitle(f"{spec.scenario}: tracking errors over {len(table)} plants")
    fig.tight_layout()
    save(fig, "errors_hist.png")
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for k in spec.controllers:
        ax.scatter(table[f"{k}_path_error_avg_mm"], table[f"{k}_effort"], s=6, alpha=0.6, color=COLORS[k],
                   label=k.upper())
    ax.set_xlabel("average path error (mm)")
    ax.set_ylabel("effort (N² s)")
    ax.legend()
    ax.set_title(f"{spec.scenario}: effort against path error, per run")
    fig.tight_layout()
    save(fig, "effort_vs_path_error.png")
    return files
