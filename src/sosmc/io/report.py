"""report.md and a self-contained report.html (figures embedded) from one reproduction."""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

from ..sim.metrics import METRICS
from .files import atomic_write_text

LABELS = {
    "effort_improvement_pct": ("effort improvement (Eq. 27)", "%"),
    "path_error_max_mm": ("path error max", "mm"),
    "path_error_avg_mm": ("path error avg", "mm"),
    "x_error_avg_mm": ("x-error avg", "mm"),
    "yaw_error_max_deg": ("yaw error max", "deg"),
    "yaw_error_avg_deg": ("yaw error avg", "deg"),
}


def _fmt(v) -> str:
    if v is None:
        return "—"
    return f"{v:.3e}" if v != 0 and (abs(v) >= 1e6 or abs(v) < 1e-2) else f"{v:.4g}"


def comparison_rows(summary: dict) -> list[list[str]]:
    """One row per published number: scenario, quantity, controller, paper, this run, difference, ratio."""
    rows = []
    for name, s in summary["scenarios"].items():
        for key, published in s.get("paper", {}).items():
            label, unit = LABELS.get(key, (key, ""))
            if key == "effort_improvement_pct":
                ours = s["effort_improvement_pct"]
                rows.append([name, f"{label} ({unit})", "SOSMC vs SMC", _fmt(published), _fmt(ours),
                             f"{ours - published:+.2f} pp", ""])
                continue
            values = published if isinstance(published, list) else [published]
            for ctrl, pub in zip(("smc", "sosmc"), values):
                ours = s[ctrl][key]
                rows.append([name, f"{label} ({unit})", ctrl.upper(), _fmt(pub), _fmt(ours), f"{ours - pub:+.3g}",
                             f"{ours / pub:.2f}x" if pub else ""])
    return rows


def metric_rows(summary: dict) -> list[list[str]]:
    rows = []
    for name, s in summary["scenarios"].items():
        for ctrl in ("smc", "sosmc"):
            rows.append([name, ctrl.upper()] + [_fmt(s[ctrl][k]) for k in METRICS])
    return rows


def ablation_rows(ablation: dict) -> list[list[str]]:
    rows = []
    for name, modes in ablation.items():
        for mode, r in modes.items():
            rows.append([name, mode, _fmt(r["effort"]), f"{r['improvement']:.2f}", _fmt(r["path_avg"]),
                         _fmt(r["path_max"]), f"{100 * r['costate_share']:.2g}"])
    return rows


def explanation(summary: dict, ablation: dict, extras: dict) -> list[str]:
    """Paragraphs explaining the gaps, each backed by a number measured in this run."""
    paras = []
    shares = [r["costate_share"] for modes in ablation.values() for m, r in modes.items() if m != "none"]
    spread = max(abs(modes["windowed"]["improvement"] - modes["none"]["improvement"]) for modes in ablation.values()) if ablation else 0.0
    if shares:
        paras.append(
            f"**The costate barely acts.** Across the scenarios the costate part of the SOSMC step, "
            f"delta (.) B'M^-T P1, is at most {100 * max(shares):.2g} % of the applied force (rms), and the "
            f"windowed, receding and no-costate variants differ in effort improvement by at most {spread:.2g} "
            "percentage points. With Q = 2 I and a mass matrix of 500-1800 kg (kg m^2), M^-1 P1 is tiny, so "
            "SOSMC reduces to f = (I - delta U) f_SMC: its saving is what the closed loop gives up in tracking "
            "when every input is scaled down by (1 - delta), and the published savings cannot come from the "
            "costate either."
        )
    bounds = []
    for name, sc in summary["scenarios"].items():
        by = sc.get("effort_by_input")
        if by and "delta" in by:
            kept = sum((1 - d) ** 2 * e for d, e in zip(by["delta"], by["smc"])) / sum(by["smc"])
            pub = sc.get("paper", {}).get("effort_improvement_pct")
            bounds.append(f"{name} {sc['effort_improvement_pct']:.1f} / {100 * (1 - kept):.1f}"
                          + (f" / {pub:g}" if pub is not None else ""))
    if bounds:
        paras.append(
            "**The published savings lie between this run's and the open-loop bound.** Scaling the SMC force history by (1 - delta) "
            "with no feedback reply would save 1 - sum_i (1 - delta_i)^2 E_i / sum_i E_i of the effort (E_i the "
            "SMC effort of input i). This run / that bound / the paper, in %: " + "; ".join(bounds) + ". In "
            "this closed loop the SMC feedback wins back most of the force it is denied (the vehicle still needs "
            "it to follow the path), so the saving is a fraction of the bound; the published figures lie "
            "between the two, as if the authors' loop gave back much less of the force it was denied."
        )
    depth = summary["scenarios"].get("depth")
    if depth and "M" in depth.get("effort_by_input", {}).get("inputs", []):
        by = depth["effort_by_input"]
        i = by["inputs"].index("M")
        share = by["smc"][i] / sum(by["smc"])
        th_smc, th_sos = (math.degrees(depth[c]["final_eta"][4]) for c in ("smc", "sosmc"))
        ratio = (math.sin(math.radians(th_sos)) / math.sin(math.radians(th_smc))) ** 2
        saved = 100 * (1 - by["sosmc"][i] / by["smc"][i])
        paras.append(
            "**Steady-state effort is set by the plant, not the controller.** In depth the pitch moment carries "
            f"{100 * share:.0f} % of SMC's effort: a sustained moment against the plant's restoring "
            "(296.1 + 314.2) sin(theta) N m, which both controllers must deliver. SOSMC saves only by settling "
            f"lower, at theta = {th_sos:.2f} deg against SMC's {th_smc:.2f} deg (target 20 deg), where less "
            f"moment is needed: (sin ratio)^2 = {ratio:.3f}, i.e. {100 * (1 - ratio):.1f} % less, and the pitch "
            f"input's measured saving is {saved:.1f} %. A 21.75 % saving would need the vehicle to give up "
            "several degrees of pitch, which the sliding term with lambda_M = 3 does not allow on this plant."
        )
    if extras:
        diffs = ", ".join(
            f"{name} {summary['scenarios'][name]['effort_improvement_pct']:.2f} -> {e['improvement']:.2f} %"
            for name, e in extras.items()
        )
        dt = next(iter(extras.values()))["dt"]
        paras.append(
            f"**The authors' step h = {dt:g} s does not explain it.** Effort improvement at h = "
            f"{summary['settings'].get('dt', 0.01):g} s -> h = {dt:g} s: {diffs}."
        )
    paras.append(
        "**What the paper does not give.** The paper's text omits S2 for depth and lawn-mower (taken as I, "
        "as for heading), the initial states, the costate's boundary handling, the effort's time base and the "
        "authors' own plant (they kept roll in M and overwrote phi = p = 0, which shifts sway terms by under "
        "1 %, SPEC §2). The error figures are reproduced within about a factor of two; the effort savings, "
        "which hinge on how much tracking accuracy the authors' plant gave away, are not. No constant was "
        "tuned per scenario to close the gap."
    )
    return paras


# --------------------------------------------------------------------------- rendering
def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(header, rows) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _md_inline_to_html(text: str) -> str:
    import re

    t = html.escape(text)
    return re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)


def write_report(out: Path, summary: dict, ablation: dict, extras: dict, figures: list[Path]) -> None:
    out = Path(out)
    comp_h = ["scenario", "quantity", "controller", "paper", "this run", "difference", "ratio"]
    met_h = ["scenario", "controller"] + [f"{k} ({u})" for k, (u, _) in METRICS.items()]
    abl_h = ["scenario", "costate", "SOSMC effort (N^2 s)", "improvement (%)", "path avg (mm)", "path max (mm)",
             "costate share of f (%)"]
    s = summary["settings"]
    blocks = [
        ("h1", "sosmc reproduction of Sarkar et al., robust energy efficient AUV controller"),
        ("p", f"sosmc {summary['sosmc_version']}; RK4, h = {s.get('dt')} s; SOSMC costate "
              f"'{s.get('costate')}'; plant uncertainty '{s.get('uncertainty')}'; wall time "
              f"{summary.get('wall_time_s', 0):.1f} s."),
        ("h2", "Published numbers beside this run"),
        ("table", (comp_h, comparison_rows(summary))),
        ("h2", "Every metric of this run"),
        ("table", (met_h, metric_rows(summary))),
        ("h2", "Costate-mode ablation (SOSMC; improvement against the same SMC run)"),
        ("table", (abl_h, ablation_rows(ablation))),
        ("h2", "Why the reproduction differs"),
    ]
    blocks += [("p", p) for p in explanation(summary, ablation, extras)]
    blocks.append(("h2", "Figures (SMC red, SOSMC blue, desired black)"))
    blocks += [("img", f) for f in figures]

    md, body = [], []
    for kind, content in blocks:
        if kind == "h1":
            md.append(f"# {content}\n")
            body.append(f"<h1>{html.escape(content)}</h1>")
        elif kind == "h2":
            md.append(f"## {content}\n")
            body.append(f"<h2>{html.escape(content)}</h2>")
        elif kind == "p":
            md.append(content + "\n")
            body.append(f"<p>{_md_inline_to_html(content)}</p>")
        elif kind == "table":
            md.append(_md_table(*content) + "\n")
            body.append(_html_table(*content))
        elif kind == "img":
            rel = Path(content).relative_to(out).as_posix()
            md.append(f"![{Path(content).stem}]({rel})\n")
            data = base64.b64encode(Path(content).read_bytes()).decode()
            body.append(f'<figure><img alt="{html.escape(Path(content).stem)}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{html.escape(Path(content).stem)}</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
             "table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px}"
             "th{background:#f3f3f3}img{max-width:100%}figcaption{font-size:12px;color:#666}")
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>sosmc reproduction</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n")
    atomic_write_text(out / "report.md", "\n".join(md))
    atomic_write_text(out / "report.html", page)
