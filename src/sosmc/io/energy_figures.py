"""The figures of the energy study (``DIR/figures/``): energy and endurance per condition, and each thruster's
electrical power over one run. SMC red, SOSMC blue; each PNG carries its caption (:func:`sosmc.io.figures.caption`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import SMC, SOSMC, _figure, _save, _shared_legend

COLORS = {"smc": SMC, "sosmc": SOSMC}


def _bar_panel(ax, summary: dict, metric: str, ylabel: str) -> None:
    conds = list(summary["statistics"])
    ctrls = [k for k in ("smc", "sosmc") if k in summary["statistics"][conds[0]]]
    width = 0.8 / len(ctrls)
    x = np.arange(len(conds))
    for j, k in enumerate(ctrls):
        means, lo, hi = [], [], []
        for c in conds:
            d = summary["statistics"][c][k][metric]
            m = np.nan if d["mean"] is None else d["mean"]
            ci = d["ci95"]
            means.append(m)
            lo.append(0.0 if ci[0] is None else m - ci[0])  # n = 1 (nothing random): no interval
            hi.append(0.0 if ci[1] is None else ci[1] - m)
        ax.bar(x + (j - (len(ctrls) - 1) / 2) * width, means, width, yerr=[lo, hi], capsize=3, color=COLORS[k],
               label=k.upper())
    ax.set_xticks(x, [f"{c}\n(n = {summary['conditions'][c]['n']})" for c in conds])
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def energy_bars(summary: dict, path: Path) -> Path:
    """Energy (Wh, thrusters and hotel) and endurance (h) per condition, SMC and SOSMC side by side, 95 % CIs."""
    fig, axs = _figure(1, 2, figsize=(10, 4.2))
    _bar_panel(axs[0], summary, "energy_Wh", "energy (Wh)")
    _bar_panel(axs[1], summary, "endurance_h", "endurance (h)")
    axs[0].set_title("electrical energy, thrusters + hotel")
    axs[1].set_title(f"endurance on {summary['assumed']['thrusters']['battery_Wh']:g} Wh")
    sc = summary["scenario"]
    fig.suptitle(f"{sc['name']}: {sc['t_final_s']:g} s per run")
    _shared_legend(fig, axs)
    return _save(fig, path, f"Electrical energy (thrusters and the {summary['assumed']['thrusters']['hotel_W']:g} W "
                 f"hotel load) and battery endurance of SMC and SOSMC on {sc['name']} under each realism condition; "
                 "bars are means over the paired draws, error bars their 95 % confidence intervals (none where the "
                 "condition has nothing random, n = 1).")


def thruster_power(records: dict, record_dt: float, names, condition: str, scenario: str, path: Path) -> Path:
    """Each thruster's electrical power (W) over one run, SMC and SOSMC on the same draw."""
    p = len(names)
    cols = 2 if p > 1 else 1
    rows = int(np.ceil(p / cols))
    fig, axs = _figure(rows, cols, figsize=(5 * cols, 2.2 * rows + 0.8), sharex=True, squeeze=False)
    for i, name in enumerate(names):
        ax = axs.ravel()[i]
        for k, rec in records.items():
            P = np.asarray(rec["power"])[:, i]
            ax.plot(np.arange(P.shape[0]) * record_dt, P, color=COLORS[k], lw=0.8, label=k.upper())
        ax.set_title(name, fontsize=9)
        ax.set_ylabel("power (W)")
        ax.grid(alpha=0.3)
    for ax in axs.ravel()[p:]:
        ax.set_visible(False)
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"{scenario}: thruster electrical power, condition '{condition}', run 0")
    _shared_legend(fig, axs)
    return _save(fig, path, f"Electrical power of each thruster over run 0 of the '{condition}' condition on "
                 f"{scenario}, SMC and SOSMC on the same current and noise draw (sampled every {record_dt:g} s).")


FIGURES = ("energy_bars.png", "thruster_power.png")


def write_figures(summary: dict, records: dict, record_dt: float, condition: str, names, folder: Path) -> list[Path]:
    """energy_bars.png and thruster_power.png (:data:`FIGURES`) in ``folder``."""
    folder = Path(folder)
    return [energy_bars(summary, folder / FIGURES[0]),
            thruster_power(records, record_dt, names, condition, summary["scenario"]["name"], folder / FIGURES[1])]


__all__ = ["FIGURES", "energy_bars", "thruster_power", "write_figures"]
