"""The paper's Figs. 3-10 regenerated from recorded runs: SMC red, SOSMC blue, desired black.

Each figure carries its caption, one sentence saying what it shows, in the PNG's ``Description``
text chunk (read back by :func:`caption`); the report prints it under the figure.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import SosmcError  # noqa: E402
from .files import atomic_write  # noqa: E402
from .results import POSE, inputs  # noqa: E402

SMC, SOSMC, DESIRED = "tab:red", "tab:blue", "black"
FTF = r"$f^{\mathsf{T}} f$"  # the summand of Eq. 27, in mathtext


CAPTION_KEY = "Description"


def _save(fig, path: Path, caption: str) -> Path:
    """Write ``fig`` as PNG (atomically) with ``caption`` in its text chunk, and close it."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png", metadata={CAPTION_KEY: caption}))
    plt.close(fig)
    return path


def caption(path) -> str | None:
    """The caption stored in a figure written here (None for a PNG without one)."""
    from PIL import Image

    with Image.open(path) as im:
        return (getattr(im, "text", None) or {}).get(CAPTION_KEY)


def _figure(*args, **kwargs):
    """A figure whose layout leaves room for a shared legend below the panels."""
    return plt.subplots(*args, layout="constrained", **kwargs)


def _shared_legend(fig, axs, fontsize=9) -> None:
    """One legend for every panel (desired / SMC / SOSMC ...): each distinct label, in the order first drawn."""
    seen = {}
    for ax in np.ravel(axs):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 6),
               fontsize=fontsize, frameon=False)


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


def _unpanelled(title: str) -> str:
    """A panel's title without its "(a) " tag, as its axis label."""
    return title.split(") ", 1)[1] if title.startswith("(") else title


def _eta(i, scale=1.0):
    return lambda ds: scale * ds[POSE[i][0]].values


def _eta_d(i, scale=1.0):
    return lambda ds: scale * ds[POSE[i][0] + "_d"].values


def _force(name):
    return lambda ds: ds[f"f_{name}"].values


DEG = 180 / np.pi


def fig3_payload(ds, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 3))
    sel = ds.time.values <= 30
    ax.plot(ds.time.values[sel], ds.payload.values[sel], color="k")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("payload (kg)")
    ax.set_title("Fig. 3  |sinusoidal| payload variation $m_p(t)$", fontsize=10)
    ax.grid(alpha=0.3)
    return _save(fig, out / "fig03_payload.png",
                 "Fig. 3. The payload mass m_p(t) carried in the depth run, a rectified sine, over its first 30 s: "
                 "the plant change both controllers must ride out.")


def fig4_depth(smc, sosmc, out: Path) -> Path:
    fig, axs = _figure(2, 2, figsize=(10, 7))
    _pair(axs[0, 0], smc, sosmc, _eta(0), _eta_d(0), "x (m)", "(a) surge")
    _pair(axs[0, 1], smc, sosmc, lambda d: d.x_error.values, None, "$x - x_d$ (mm)",
          "(b) X-positional error")
    _pair(axs[1, 0], smc, sosmc, _eta(2), _eta_d(2), "z (m)", "(c) heave (depth)")
    _pair(axs[1, 1], smc, sosmc, _eta(4, DEG), _eta_d(4, DEG), "θ (deg)", "(d) pitch")
    fig.suptitle("Fig. 4  depth control with surge and pitch")
    _shared_legend(fig, axs)
    return _save(fig, out / "fig04_depth_tracking.png",
                 "Fig. 4. Depth control, SMC against SOSMC: (a) the surge position x, (b) its error x − x_d, "
                 "(c) the depth z and (d) the pitch angle θ, each beside the desired trajectory.")


def _effort_row(smc, sosmc, panels, title, path: Path, text: str) -> Path:
    fig, axs = _figure(1, len(panels), figsize=(13, 3.9))
    for ax, (name, lab) in zip(axs, panels):
        _pair(ax, smc, sosmc, _force(name), None, _unpanelled(lab), lab)
    fig.suptitle(title)
    _shared_legend(fig, axs)
    return _save(fig, path, text)


def fig5_depth_effort(smc, sosmc, out: Path) -> Path:
    panels = [("X", "(a) surge X (N)"), ("Z", "(b) heave Z (N)"), ("M", "(c) pitch M (N m)")]
    return _effort_row(smc, sosmc, panels, "Fig. 5  control effort, depth control", out / "fig05_depth_effort.png",
                       "Fig. 5. The control inputs of the depth run, SMC against SOSMC: the surge force X, "
                       "the heave force Z and the pitch moment M.")


def fig6_heading(smc, sosmc, out: Path) -> Path:
    fig, axs = _figure(2, 2, figsize=(10, 7))
    _pair(axs[0, 0], smc, sosmc, _eta(0), _eta_d(0), "x (m)", "(a) surge")
    _pair(axs[0, 1], smc, sosmc, _eta(1), _eta_d(1), "y (m)", "(b) sway")
    _pair(axs[1, 0], smc, sosmc, _eta(5, DEG), _eta_d(5, DEG), "ψ (deg)", "(c) yaw")
    _pair(axs[1, 1], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)", "(d) path error")
    fig.suptitle("Fig. 6  30° heading step with surge and sway")
    _shared_legend(fig, axs)
    return _save(fig, out / "fig06_heading_tracking.png",
                 "Fig. 6. The 30° heading step, SMC against SOSMC: (a) the surge position x, (b) the sway "
                 "position y and (c) the yaw angle ψ beside the desired trajectory, and (d) the path error.")


def fig7_heading_effort(smc, sosmc, out: Path) -> Path:
    panels = [("X", "(a) surge X (N)"), ("Y", "(b) sway Y (N)"), ("N", "(c) yaw N (N m)")]
    return _effort_row(smc, sosmc, panels, "Fig. 7  control effort, heading control",
                       out / "fig07_heading_effort.png",
                       "Fig. 7. The control inputs of the heading run, SMC against SOSMC: the surge force X, "
                       "the sway force Y and the yaw moment N.")


def _xy(ax, ds, **kw):
    """A horizontal path, north X up and east Y across."""
    ax.plot(ds.y.values, ds.x.values, **kw)


def fig8_lawnmower_path(smc, sosmc, out: Path, others: dict | None = None) -> Path:
    fig, axs = _figure(1, 2, figsize=(12, 4.9))
    ax = axs[0]
    ax.plot(smc.y_d.values, smc.x_d.values, color=DESIRED, lw=1.5, label="desired")
    _xy(ax, smc, color=SMC, lw=1.0, label="SMC")
    _xy(ax, sosmc, color=SOSMC, lw=1.0, ls="--", label="SOSMC")
    for name, ds in (others or {}).items():
        ax.plot(ds.y_d.values, ds.x_d.values, lw=0.8, alpha=0.5, label=f"desired {_label(name)}")
    ax.set_xlabel("Y (m, east)")
    ax.set_ylabel("X (m, north)")
    ax.set_title("(a) lawn-mower path in the X-Y plane", fontsize=10)
    ax.grid(alpha=0.3)
    _pair(axs[1], smc, sosmc, _eta(5, DEG), _eta_d(5, DEG), "ψ (deg)", "(b) yaw")
    name = _label(smc.attrs["scenario"])
    fig.suptitle(f"Fig. 8  {name} path")
    _shared_legend(fig, axs)
    return _save(fig, out / "fig08_lawnmower_path.png",
                 f"Fig. 8. The {name} run, SMC against SOSMC: (a) the path in the horizontal plane "
                 "(north X against east Y) and (b) the yaw angle ψ, each beside the desired one.")


def fig9_lawnmower_errors(smc, sosmc, out: Path) -> Path:
    fig, axs = _figure(1, 2, figsize=(12, 4.1))
    _pair(axs[0], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)", "(a) path error")
    _pair(axs[1], smc, sosmc, lambda d: np.abs(d.yaw_error.values), None, "|yaw error| (deg)", "(b) yaw error")
    name = _label(smc.attrs["scenario"])
    fig.suptitle(f"Fig. 9  tracking errors, {name}")
    _shared_legend(fig, axs)
    return _save(fig, out / "fig09_lawnmower_errors.png",
                 f"Fig. 9. The tracking errors of the {name} run, SMC against SOSMC: (a) the path error "
                 "|p − p_d| and (b) the magnitude of the yaw error.")


def fig10_lawnmower_effort(smc, sosmc, out: Path, transient_s: float = 30.0) -> Path:
    fig, axs = _figure(2, 2, figsize=(11, 7.3))
    for ax, (name, lab) in zip(axs.flat[:3], [("X", "(a) surge X (N)"), ("Y", "(b) sway Y (N)"), ("N", "(c) yaw N (N m)")]):
        _pair(ax, smc, sosmc, _force(name), None, _unpanelled(lab), lab)
    ax = axs[1, 1]
    for ds, c, ls, lab in ((smc, SMC, "-", "SMC"), (sosmc, SOSMC, "--", "SOSMC")):
        sel = ds.time.values <= transient_s
        ax.plot(ds.time.values[sel], (inputs(ds)[sel] ** 2).sum(-1), color=c, ls=ls, label=lab)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{FTF} (N²)")
    ax.set_title(f"(d) total transient effort, first {transient_s:g} s", fontsize=10)
    ax.grid(alpha=0.3)
    name = _label(smc.attrs["scenario"])
    fig.suptitle(f"Fig. 10  control effort, {name}")
    _shared_legend(fig, axs)
    return _save(fig, out / "fig10_lawnmower_effort.png",
                 f"Fig. 10. The control inputs of the {name} run, SMC against SOSMC: (a) the surge force X, "
                 f"(b) the sway force Y, (c) the yaw moment N and (d) the instantaneous effort fᵀf over the "
                 f"first {transient_s:g} s.")


def lawnmower_sizes(runs: dict, out: Path) -> Path:
    """Extra: the three lawn-mower sizes side by side (paths and path errors)."""
    names = [k for k in runs if k.startswith("lawnmower")]
    fig, axs = _figure(2, len(names), figsize=(5 * len(names), 7.3), squeeze=False)
    for j, name in enumerate(names):
        smc, sosmc = runs[name]
        ax = axs[0, j]
        ax.plot(smc.y_d.values, smc.x_d.values, color=DESIRED, lw=1.5, label="desired")
        _xy(ax, smc, color=SMC, lw=1.0, label="SMC")
        _xy(ax, sosmc, color=SOSMC, lw=1.0, ls="--", label="SOSMC")
        ax.set_title(_label(name), fontsize=10)
        ax.set_xlabel("Y (m, east)")
        ax.set_ylabel("X (m, north)")
        ax.grid(alpha=0.3)
        _pair(axs[1, j], smc, sosmc, lambda d: d.path_error.values, None, "path error (mm)",
              f"path error, {_label(name)}")
    fig.suptitle("The lawn-mower sizes side by side")
    _shared_legend(fig, axs)
    sizes = ", ".join(_label(n).removeprefix("lawn-mower ") for n in names)
    return _save(fig, out / "lawnmower_sizes.png",
                 f"The lawn-mower sizes side by side ({sizes}), SMC against SOSMC: each path in the "
                 "horizontal plane beside the desired one (top) and its path error (bottom).")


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


# --------------------------------------------------------------------------- exact vs the authors' numerics
NUMERICS_STYLE = {"exact": dict(ls="-", lw=1.2), "authors": dict(ls="--", lw=1.2)}
NUMERICS_LABEL = {"exact": "exact (RK4, 0.01 s)", "authors": "authors' (ode5, 0.1 s)"}
CONTROLLER_COLOR = {"smc": SMC, "sosmc": SOSMC}
SCENARIO_COLORS = ("tab:purple", "tab:green", "tab:orange", "tab:brown", "tab:cyan", "tab:pink", "tab:olive")
HEADLINE = "lawnmower_25x15"


def effort_total(s: dict) -> float:
    """Eq. 27's sum Σ f'f h of one run (the loop's own metric, carried in the series)."""
    return float(s["effort"])


def saving_after(smc: dict, sosmc: dict) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 27 over the samples with t >= t0, for every sample time t0: (t0, saving in %)."""
    t = np.asarray(smc["t"])
    late_smc = effort_total(smc) - np.asarray(smc["effort_cum"])
    late_sos = effort_total(sosmc) - np.asarray(sosmc["effort_cum"])
    with np.errstate(divide="ignore", invalid="ignore"):
        saving = 100.0 * (1.0 - late_sos / late_smc)
    return t, saving


def effort_through(s: dict) -> np.ndarray:
    """Σ f'f h through each recorded sample: the effort up to the next record, and the total at the last."""
    return np.append(np.asarray(s["effort_cum"])[1:], effort_total(s))


def saving_accumulated(smc: dict, sosmc: dict) -> tuple[np.ndarray, np.ndarray]:
    """(E_SMC(t) - E_SOSMC(t)) / E_SMC(T) in %: how much of Eq. 27's saving is made up to t."""
    t = np.asarray(smc["t"])
    return t, 100.0 * (effort_through(smc) - effort_through(sosmc)) / effort_total(smc)


def published_savings(names) -> dict:
    """The published Eq. 27 saving of each built-in scenario (None where a scenario has none)."""
    from .scenarios import load_scenario

    papers = {}
    for name in names:
        try:
            papers[name] = load_scenario(name).paper.get("effort_improvement_pct")
        except SosmcError:  # not a built-in scenario: nothing published to draw
            papers[name] = None
    return papers


def _label(name: str) -> str:
    return name.replace("lawnmower_", "lawn-mower ").replace("x", "\u00d7") if name.startswith("lawnmower") else name


def _second_input(runs: dict) -> str:
    """The input beside surge to show: the one (other than X) with most SMC effort in the first 5 s."""
    s = runs["authors"]["smc"] if "authors" in runs else next(iter(runs.values()))["smc"]
    sel = np.asarray(s["t"]) <= 5.0
    e = (np.asarray(s["f"])[sel] ** 2).sum(0)
    names = list(s["inputs"])
    order = [i for i in np.argsort(-e) if names[i] != "X"]
    return names[order[0]]


def numerics_spike(name: str, runs: dict, out: Path, t_max: float = 5.0) -> Path:
    """The first seconds of the surge force and the main rotational input, SMC and SOSMC, both numerics."""
    second = _second_input(runs)
    unit = {"X": "N", "Y": "N", "Z": "N", "K": "N m", "M": "N m", "N": "N m"}
    what = {"X": "surge X", "Y": "sway Y", "Z": "heave Z", "K": "roll K", "M": "pitch M", "N": "yaw N"}
    long = {"X": "surge force X", "Y": "sway force Y", "Z": "heave force Z", "K": "roll moment K",
            "M": "pitch moment M", "N": "yaw moment N"}
    numerics = [k for k in ("exact", "authors") if k in runs]
    fig, axs = _figure(2, len(numerics), figsize=(6 * len(numerics), 6.8), sharex=True, sharey="row",
                       squeeze=False)
    for j, num in enumerate(numerics):
        for i, inp in enumerate(("X", second)):
            ax = axs[i, j]
            for ctrl in ("smc", "sosmc"):
                s = runs[num][ctrl]
                t, f = np.asarray(s["t"]), np.asarray(s["f"])
                sel = t <= t_max + 1e-9
                k = list(s["inputs"]).index(inp)
                kw = dict(color=CONTROLLER_COLOR[ctrl], lw=1.1, ls="-" if ctrl == "smc" else "--", label=ctrl.upper())
                if num == "authors":  # the logged samples
                    ax.plot(t[sel], f[sel, k], marker="o", ms=2.5, **kw)
                else:  # the held force of each step, shown at the recorded samples
                    ax.step(t[sel], f[sel, k], where="post", **kw)
            peak = max(np.abs(np.asarray(runs[num][c]["f"])[np.asarray(runs[num][c]["t"]) <= t_max + 1e-9,
                                                         list(runs[num][c]["inputs"]).index(inp)]).max()
                       for c in ("smc", "sosmc"))
            ax.set_title(f"{what.get(inp, inp)}, {NUMERICS_LABEL[num]} numerics  (peak |f| {peak:.0f} {unit.get(inp, '')})",
                         fontsize=9.5)
            ax.set_ylabel(f"{what.get(inp, inp)} ({unit.get(inp, '')})")
            ax.grid(alpha=0.3)
            ax.axhline(0, color="0.5", lw=0.6)
            if i == 1:
                ax.set_xlabel("time (s)")
    fig.suptitle(f"{_label(name)}: the first {t_max:g} s of the forces, exact vs the authors' numerics "
                 "(the authors' feed-forward starts from 0)", fontsize=11)
    _shared_legend(fig, axs)
    cols = ("under the exact numerics (left) and the authors' numerics (right)" if len(numerics) == 2
            else f"under the {NUMERICS_LABEL[numerics[0]]} numerics")
    return _save(fig, out / f"numerics_spike_{name}.png",
                 f"The first {t_max:g} s of the surge force X and the {long.get(second, second)} of the "
                 f"{_label(name)} run, SMC against SOSMC, {cols}: "
                 "the authors' Derivative-block feed-forward starts from 0, and the jump of the desired velocity "
                 "over the first step commands a force spike at the first logged sample.")


def _log_time_panel(ax, ylabel: str, title: str, legend_size: float) -> None:
    """A panel against time on a log axis: labels, title, grid and legend."""
    ax.set_xscale("log")
    ax.set_xlabel("time t (s, log scale)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=legend_size)


def numerics_effort(name: str, runs: dict, out: Path, paper: float | None = None) -> Path:
    """Cumulative Σ f'f h against time (log time axis) and how much of the saving is made up to each t."""
    fig, axs = plt.subplots(1, 2, figsize=(13, 4.8))
    numerics = [k for k in ("exact", "authors") if k in runs]
    ax = axs[0]
    for num in numerics:
        for ctrl in ("smc", "sosmc"):
            s = runs[num][ctrl]
            t, e = np.asarray(s["t"]), effort_through(s)
            sel = (t > 0) & (e > 0)
            ax.plot(t[sel], e[sel], color=CONTROLLER_COLOR[ctrl], **NUMERICS_STYLE[num],
                    label=f"{ctrl.upper()}, {NUMERICS_LABEL[num]}: E(T) = {effort_total(s):.3g}")
    ax.set_yscale("log")
    _log_time_panel(ax, "$E(t) = h\\,\\Sigma\\, f^{\\mathsf{T}} f$ up to t (N² s, log scale)",
                    "(a) cumulative effort of each controller", 7.5)
    ax = axs[1]
    for num in numerics:
        t, acc = saving_accumulated(runs[num]["smc"], runs[num]["sosmc"])
        total = acc[-1]
        late = saving_after(runs[num]["smc"], runs[num]["sosmc"])[1][np.searchsorted(t, 1.0 - 1e-9)]
        ax.plot(t[t > 0], acc[t > 0], color="k", **NUMERICS_STYLE[num],
                label=f"{NUMERICS_LABEL[num]}: Eq. 27 = {total:.2f} % (after 1 s: {late:.2f} %)")
    if paper is not None:
        ax.axhline(paper, color="tab:green", lw=1.0, ls=":", label=f"published Eq. 27: {paper:g} %")
    ax.axvline(1.0, color="0.5", lw=0.6)
    ax.axhline(0.0, color="0.5", lw=0.6)
    _log_time_panel(ax, r"$(E_{\rm SMC}(t) - E_{\rm SOSMC}(t))\,/\,E_{\rm SMC}(T)$  (%)",
                    "(b) the part of Eq. 27's saving made up to t (equals Eq. 27 at t = T)", 8)
    fig.suptitle(f"{_label(name)}: when the effort and the saving are made, exact vs the authors' numerics",
                 fontsize=11)
    return _save(fig, out / f"numerics_effort_{name}.png",
                 f"When the effort and the saving of the {_label(name)} run are made, both numerics: (a) the "
                 "cumulative effort E(t) = h Σ fᵀf of each controller up to t and (b) the part of Eq. 27's saving "
                 "made up to t, (E_SMC(t) − E_SOSMC(t)) / E_SMC(T), beside the published saving (log time axis).")


def _grid(n: int):
    """Panels for n scenarios, plus a spare axis (for the legend) when the grid has room."""
    cols = min(3, n)
    rows = -(-(n + 1) // cols) if n > 1 else 1
    fig, axs = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax in axs.flat[n:]:
        ax.set_visible(False)
    spare = axs.flat[n] if axs.size > n else None
    return fig, list(axs.flat[:n]), spare


def _legend(axs, spare, fontsize=8.5):
    if spare is None:
        axs[0].legend(fontsize=7)
        return
    seen = {}
    for ax in axs:  # every distinct entry, in the order first drawn
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    handles, labels = list(seen.values()), list(seen)
    spare.set_visible(True)
    spare.axis("off")
    spare.legend(handles, labels, loc="center", fontsize=fontsize, frameon=False)


def numerics_power_all(series: dict, out: Path, t_max: float = 5.0) -> Path:
    """f'f (the integrand of Eq. 27) over the first seconds of every scenario, log scale."""
    fig, axs, spare = _grid(len(series))
    for ax, (name, runs) in zip(axs, series.items()):
        for num in ("exact", "authors"):
            if num not in runs:
                continue
            for ctrl in ("smc", "sosmc"):
                s = runs[num][ctrl]
                t, f = np.asarray(s["t"]), np.asarray(s["f"])
                sel = t <= t_max + 1e-9
                ff = (f[sel] ** 2).sum(-1)
                ff = np.where(ff > 0, ff, np.nan)  # log scale: the authors' zero sample at t = 0 is left out
                ax.plot(t[sel], ff, color=CONTROLLER_COLOR[ctrl], **NUMERICS_STYLE[num],
                        marker="o" if num == "authors" else None, ms=2,
                        label=f"{ctrl.upper()}, {NUMERICS_LABEL[num]}")
        ax.set_yscale("log")
        ax.set_title(_label(name), fontsize=10)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{FTF} (N²)")
        ax.grid(alpha=0.3, which="both")
    _legend(axs, spare)
    fig.suptitle(f"{FTF}, the summand of Eq. 27, over the first {t_max:g} s (log scale): under the authors' numerics "
                 "the t = 0.1 s sample spikes", fontsize=11)
    return _save(fig, out / "numerics_power_all.png",
                 f"The instantaneous effort fᵀf of every scenario over the first {t_max:g} s (log scale), SMC "
                 "against SOSMC under both numerics: under the authors' numerics the sample at t = 0.1 s spikes.")


def numerics_saving_after(series: dict, out: Path, papers: dict | None = None, fraction: float = 0.8) -> Path:
    """Eq. 27 over [t0, T] as a function of t0, every scenario, both numerics (t0 up to ``fraction`` T)."""
    papers = papers or {}
    fig, axs, spare = _grid(len(series))
    for ax, (name, runs) in zip(axs, series.items()):
        for num in ("exact", "authors"):
            if num not in runs:
                continue
            t, sav = saving_after(runs[num]["smc"], runs[num]["sosmc"])
            sel = t <= fraction * t[-1]
            ax.plot(t[sel], sav[sel], color="k", **NUMERICS_STYLE[num], label=f"{NUMERICS_LABEL[num]} numerics")
        if papers.get(name) is not None:
            ax.axhline(papers[name], color="tab:green", lw=1.0, ls=":", label="published Eq. 27 (whole run)")
        ax.axhline(0, color="0.5", lw=0.6)
        ax.axvline(1.0, color="0.5", lw=0.6)
        ax.set_xscale("symlog", linthresh=0.1, linscale=0.4)
        ax.set_xlim(left=0.0)
        ax.set_title(_label(name), fontsize=10)
        ax.set_xlabel("$t_0$ (s; linear below 0.1 s, log above)")
        ax.set_ylabel("saving over $[t_0, T]$ (%)")
        ax.grid(alpha=0.3, which="both")
    _legend(axs, spare)
    fig.suptitle("Eq. 27 over the samples with $t \\geq t_0$, against $t_0$ ($t_0 = 0$: the whole run; grey: $t_0$ = 1 s)",
                 fontsize=11)
    return _save(fig, out / "numerics_saving_after_t0.png",
                 "Eq. 27 recomputed over the samples with t ≥ t₀, against t₀, for every scenario under both "
                 "numerics: the saving left once the start-up is left out (t₀ = 0 is the whole run; dotted green, "
                 "the published whole-run saving).")


def numerics_figures(series: dict, out: Path, papers: dict | None = None) -> list[Path]:
    """Exact vs the authors' numerics from ``series[scenario][numerics][controller]`` (see
    :func:`sosmc.studies.reproduce.force_series`): the start-up spike, where the effort and the
    saving are made, and the saving over [t0, T] against t0. Returns the written files."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not series:
        return []
    head = HEADLINE if HEADLINE in series else next(iter(series))
    papers = published_savings(series) if papers is None else papers
    files = [numerics_spike(head, series[head], out),
             numerics_effort(head, series[head], out, papers.get(head)),
             numerics_power_all(series, out),
             numerics_saving_after(series, out, papers)]
    return files
