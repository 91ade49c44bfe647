"""The paper's Figs. 3-10 regenerated from recorded runs: SMC red, SOSMC blue, desired black."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .files import atomic_write  # noqa: E402

SMC, SOSMC, DESIRED = "tab:red", "tab:blue", "black"


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)
    return path


def _pair(ax, ds_smc, ds_sosmc, get, desired=None, ylabel="", title=""):
    t = ds_smc.time.values
    if desired is not None:
        ax.plot(t, desired(ds_smc), color=DESIRED, lw=1.2, label="desired")
    ax.plot(t, get(ds_smc), color=SMC, lw=1.0, label="SMC")
    ax.plot(ds_sosmc.time.values, get(ds_sosmc), color=SOSMC, lw=1.0, ls="--", label="SOSMC")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)


def _eta(i, scale=1.0):
    return lambda ds: scale * ds.eta.values[:, i]


def _eta_d(i, scale=1.0):
    return lambda ds: scale * ds.eta_d.values[:, i]


def _force(name):
    return lambda ds: ds.f.sel(input=name).values


def fig3_payload(ds, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 3))
    sel = ds.time.values <= 30
    ax.plot(ds.time.values[sel], ds.payload.values[sel], color="k")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("payload (kg)")
    ax.set_title("Fig. 3  |sinusoidal| payload variation m_p(t)", fontsize=10)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig03_payload.png")


def fig4_depth(smc, sosmc, out: Path) -> Path:
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    _pair(axs[0, 0], smc, sosmc, _eta(0), _eta_d(0), "x (m)", "(a) surge")
    _pair(axs[0, 1], smc, sosmc, lambda d: d.position_error.sel(axis="x").values, None, "x - x_d (mm)",
          "(b) X-positional error")
    _pair(axs[1, 0], smc, sosmc, _eta(2), _eta_d(2), "z (m)", "(c) heave (depth)")
    _pair(axs[1, 1], smc, sosmc, _eta(4, 180 / np.pi), _eta_d(4, 180 / np.pi), "theta (deg)", "(d) pitch")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle("Fig. 4  depth control with surge and pitch")
    return _save(fig, out / "fig04_depth_tracking.png")


def _effort_row(smc, sosmc, panels, title, path: Path) -> Path:
    fig, axs = plt.subplots(1, len(panels), figsize=(13, 3.6))
    for ax, (name, lab) in zip(axs, panels):
        _pair(ax, smc, sosmc, _force(name), None, lab, lab)
    axs[0].legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def fig5_depth_effort(smc, sosmc, out: Path) -> Path:
    panels = [("X", "(a) surge X (N)"), ("Z", "(b) heave Z (N)"), ("M", "(c) pitch M (N m)")]
    return _effort_row(smc, sosmc, panels, "Fig. 5  control effort, depth control", out / "fig05_depth_effort.png")


def fig6_heading(smc, sosmc, out: Path) -> Path:
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    _pair(axs[0, 0], smc, sosmc, _eta(0), _eta_d(0), "x (m)", "(a) surge")
    _pair(axs[0, 1], smc, sosmc, _eta(1), _eta_d(1), "y (m)", "(b) sway")
    _pair(axs[1, 0], smc, sosmc, _eta(5, 180 / np.pi), _eta_d(5, 180 / np.pi), "psi (deg)", "(c) yaw")
    _pair(axs[1, 1], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)", "(d) path error")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle("Fig. 6  30 deg heading step with surge and sway")
    return _save(fig, out / "fig06_heading_tracking.png")


def fig7_heading_effort(smc, sosmc, out: Path) -> Path:
    panels = [("X", "(a) surge X (N)"), ("Y", "(b) sway Y (N)"), ("N", "(c) yaw N (N m)")]
    return _effort_row(smc, sosmc, panels, "Fig. 7  control effort, heading control",
                       out / "fig07_heading_effort.png")


def fig8_lawnmower_path(smc, sosmc, out: Path, others: dict | None = None) -> Path:
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axs[0]
    ax.plot(smc.eta_d.values[:, 1], smc.eta_d.values[:, 0], color=DESIRED, lw=1.5, label="desired")
    ax.plot(smc.eta.values[:, 1], smc.eta.values[:, 0], color=SMC, lw=1.0, label="SMC")
    ax.plot(sosmc.eta.values[:, 1], sosmc.eta.values[:, 0], color=SOSMC, lw=1.0, ls="--", label="SOSMC")
    for name, ds in (others or {}).items():
        ax.plot(ds.eta_d.values[:, 1], ds.eta_d.values[:, 0], lw=0.8, alpha=0.5, label=f"desired {name}")
    ax.set_xlabel("Y (m, east)")
    ax.set_ylabel("X (m, north)")
    ax.set_title("(a) lawn-mower path in the X-Y plane", fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    _pair(axs[1], smc, sosmc, _eta(5, 180 / np.pi), _eta_d(5, 180 / np.pi), "psi (deg)", "(b) yaw")
    fig.suptitle(f"Fig. 8  lawn-mower path {smc.attrs['scenario']}")
    return _save(fig, out / "fig08_lawnmower_path.png")


def fig9_lawnmower_errors(smc, sosmc, out: Path) -> Path:
    fig, axs = plt.subplots(1, 2, figsize=(12, 3.8))
    _pair(axs[0], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)", "(a) path error")
    _pair(axs[1], smc, sosmc, lambda d: np.abs(d.yaw_error.values), None, "|yaw error| (deg)", "(b) yaw error")
    axs[0].legend(fontsize=8)
    fig.suptitle(f"Fig. 9  tracking errors, {smc.attrs['scenario']}")
    return _save(fig, out / "fig09_lawnmower_errors.png")


def fig10_lawnmower_effort(smc, sosmc, out: Path, transient_s: float = 30.0) -> Path:
    fig, axs = plt.subplots(2, 2, figsize=(11, 7))
    for ax, (name, lab) in zip(axs.flat[:3], [("X", "(a) surge X (N)"), ("Y", "(b) sway Y (N)"), ("N", "(c) yaw N (N m)")]):
        _pair(ax, smc, sosmc, _force(name), None, lab, lab)
    ax = axs[1, 1]
    for ds, c, ls, lab in ((smc, SMC, "-", "SMC"), (sosmc, SOSMC, "--", "SOSMC")):
        sel = ds.time.values <= transient_s
        ax.plot(ds.time.values[sel], (ds.f.values[sel] ** 2).sum(-1), color=c, ls=ls, label=lab)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("f'f (N^2)")
    ax.set_title(f"(d) total transient effort, first {transient_s:g} s", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"Fig. 10  control effort, {smc.attrs['scenario']}")
    return _save(fig, out / "fig10_lawnmower_effort.png")


def lawnmower_sizes(runs: dict, out: Path) -> Path:
    """Extra: the three lawn-mower sizes side by side (paths and path errors)."""
    names = [k for k in runs if k.startswith("lawnmower")]
    fig, axs = plt.subplots(2, len(names), figsize=(5 * len(names), 7), squeeze=False)
    for j, name in enumerate(names):
        smc, sosmc = runs[name]
        ax = axs[0, j]
        ax.plot(smc.eta_d.values[:, 1], smc.eta_d.values[:, 0], color=DESIRED, lw=1.5)
        ax.plot(smc.eta.values[:, 1], smc.eta.values[:, 0], color=SMC, lw=1.0)
        ax.plot(sosmc.eta.values[:, 1], sosmc.eta.values[:, 0], color=SOSMC, lw=1.0, ls="--")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("Y (m)")
        ax.set_ylabel("X (m)")
        ax.grid(alpha=0.3)
        _pair(axs[1, j], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)", "path error")
    return _save(fig, out / "lawnmower_sizes.png")


def paper_figures(runs: dict, out: Path) -> list[Path]:
    """All of Figs. 3-10 from ``runs[name] = (smc_dataset, sosmc_dataset)``; returns the written files."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    lm = "lawnmower_25x15" if "lawnmower_25x15" in runs else next((k for k in runs if k.startswith("lawnmower")), None)
    if "depth" in runs:
        files.append(fig3_payload(runs["depth"][0], out))
        files += [fig4_depth(*runs["depth"], out), fig5_depth_effort(*runs["depth"], out)]
    if "heading" in runs:
        files += [fig6_heading(*runs["heading"], out), fig7_heading_effort(*runs["heading"], out)]
    if lm is not None:
        files += [fig8_lawnmower_path(*runs[lm], out), fig9_lawnmower_errors(*runs[lm], out),
                  fig10_lawnmower_effort(*runs[lm], out), lawnmower_sizes(runs, out)]
    return files
