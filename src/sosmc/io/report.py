"""report.md and a self-contained report.html (figures embedded) from one reproduction."""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path

from ..sim.metrics import METRICS
from .files import atomic_write_text

LABELS = {
    "effort": ("effort", "N²\u00a0s"),
    "effort_improvement_pct": ("effort improvement (Eq. 27)", "%"),
    "path_error_max_mm": ("path error max", "mm"),
    "path_error_avg_mm": ("path error avg", "mm"),
    "x_error_avg_mm": ("x-error avg", "mm"),
    "yaw_error_max_deg": ("yaw error max", "deg"),
    "yaw_error_avg_deg": ("yaw error avg", "deg"),
    "mechanical_work_J": ("mechanical work", "J"),
}


def _header(key: str) -> str:
    """A column or row label with its unit once: "path error max (mm)"."""
    label, unit = LABELS.get(key, (key.replace("_", " "), METRICS.get(key, ("",))[0]))
    return f"{label} ({_pretty(unit)})" if unit else label


def _pretty(text: str) -> str:
    """Plain-text maths in readable Unicode: f'f -> fᵀf, N^2 -> N², h * sum -> h Σ."""
    for a, b in (("f'f", "fᵀf"), ("B'", "Bᵀ"), ("^2 s", "²\u00a0s"), ("^2", "²"), ("h * sum", "h Σ"), (" * ", " · ")):
        text = text.replace(a, b)
    return text


def _fmt(v) -> str:
    if v is None:
        return "—"
    return f"{v:.3e}" if v != 0 and (abs(v) >= 1e6 or abs(v) < 1e-2) else f"{v:.4g}"


def _ratio(ours, published) -> str:
    return "—" if ours is None or not published else f"{ours / published:.2f}"


def _pp(ours, published) -> str:
    return "—" if ours is None or published is None else f"{ours - published:+.2f}"


def saving_rows(summary: dict) -> list[list[str]]:
    """Per scenario with a published Eq. 27: the paper, the exact numerics and the authors' numerics (%),
    each numerics with its difference to the paper (percentage points)."""
    rows = []
    authors = summary.get("authors_numerics") or {}
    for name, s in summary["scenarios"].items():
        published = s.get("paper", {}).get("effort_improvement_pct")
        if published is None:
            continue
        ours = s["effort_improvement_pct"]
        theirs = authors[name]["effort_improvement_pct"] if name in authors else None
        rows.append([name, _pct(published), _pct(ours), _pp(ours, published), _pct(theirs), _pp(theirs, published)])
    return rows


def comparison_rows(summary: dict) -> list[list[str]]:
    """One row per published tracking number: scenario, quantity (with its unit), controller, paper, then the
    exact numerics and the authors' numerics, each with its ratio to the paper."""
    rows = []
    authors = summary.get("authors_numerics") or {}
    for name, s in summary["scenarios"].items():
        a = authors.get(name)
        for key, published in s.get("paper", {}).items():
            if key == "effort_improvement_pct":
                continue  # in saving_rows
            values = published if isinstance(published, list) else [published]
            for ctrl, pub in zip(("smc", "sosmc"), values):
                ours = s[ctrl][key]
                theirs = a[ctrl][key] if a else None
                rows.append([name, _header(key), ctrl.upper(), _fmt(pub), _fmt(ours), _ratio(ours, pub),
                             _fmt(theirs), _ratio(theirs, pub)])
    return rows


def metric_rows(summary: dict) -> list[list[str]]:
    rows = []
    blocks = [("exact", summary["scenarios"])]
    if summary.get("authors_numerics"):
        blocks.append(("authors'", summary["authors_numerics"]))
    for label, block in blocks:
        for name, s in block.items():
            for ctrl in ("smc", "sosmc"):
                rows.append([name, label, ctrl.upper()] + [_fmt(s[ctrl][k]) for k in METRICS])
    return rows


def ablation_rows(ablation: dict) -> list[list[str]]:
    rows = []
    for name, modes in ablation.items():
        for mode, r in modes.items():
            rows.append([name, mode, _fmt(r["effort"]), f"{r['improvement']:.2f}", _fmt(r["path_avg"]),
                         _fmt(r["path_max"]), f"{100 * r['costate_share']:.2g}"])
    return rows


MATCH_PP = 3.0  # |authors' numerics - paper| within this many percentage points counts as a match
EARLY_S = 1.0    # the start-up window of effort_improvement_after_1s_pct

# What is known about the set-up of a scenario that the authors' numerics alone do not reproduce
# (said only where the scenario misses the published saving by more than MATCH_PP).
NOT_KNOWN = {
    "depth": "the authors' Simulink model does not wire the depth run, so it is built here from the paper's §4 "
             "with the same numerics; whatever set-up gave the published figure is not in the paper",
    "heading": "the authors' Simulink model does not wire the heading run either (built here from the paper's §4)",
    "lawnmower_30x20": "the settings the authors used for the 30×20 size are not known; it is run here with "
                       "the same set-up as the other sizes",
}


def _pct(v) -> str:
    return "—" if v is None else f"{v:.2f}"


def _mm(v) -> str:
    return "—" if v is None else f"{v:.1f}"


def _pair_of(values, i):
    if values is None:
        return None
    return values[i] if isinstance(values, list) else values


def numerics_rows(summary: dict) -> list[list[str]]:
    """Per scenario: the published numbers, the authors' numerics and the exact numerics side by side."""
    rows = []
    authors = summary.get("authors_numerics", {})
    for name, ex in summary["scenarios"].items():
        pub = ex.get("paper", {})
        rows.append([name, "paper", _pct(pub.get("effort_improvement_pct")), "—", "—"]
                    + [_mm(_pair_of(pub.get(k), i)) for k in ("path_error_max_mm", "path_error_avg_mm")
                       for i in (0, 1)])
        for label, block in (("authors' numerics", authors.get(name)), ("exact numerics", ex)):
            if block is None:
                continue
            rows.append([name, label, _pct(block["effort_improvement_pct"]),
                         _pct(block.get("effort_improvement_after_1s_pct")), _pct(block.get("first_sample_share_pct"))]
                        + [_mm(block[c][k]) for k in ("path_error_max_mm", "path_error_avg_mm") for c in ("smc", "sosmc")])
    return rows


def _listing(items) -> str:
    return "; ".join(items)


def _open_loop_bound(sc: dict) -> float | None:
    """Eq. 27 if the SMC force history were scaled by (1 - delta) with no feedback reply (%)."""
    by = sc.get("effort_by_input")
    if not by or "delta" not in by or not sum(by["smc"]):
        return None
    kept = sum((1 - d) ** 2 * e for d, e in zip(by["delta"], by["smc"])) / sum(by["smc"])
    return 100 * (1 - kept)


def numerics_explanation(summary: dict) -> list[str]:
    """The mechanism behind the published savings, and how far each scenario is from them, from the summary."""
    authors = summary.get("authors_numerics") or {}
    exact = summary["scenarios"]
    a_set = summary.get("settings", {}).get("authors_numerics", {})
    h = a_set.get("dt", 0.1)
    paras = []
    if authors:
        share = _listing(f"{n} {b['first_sample_share_pct']:.1f} %" for n, b in authors.items())
        whole = _listing(f"{n} {b['effort_improvement_pct']:.2f} % (after {EARLY_S:g} s: "
                         f"{b['effort_improvement_after_1s_pct']:.2f} %)" for n, b in authors.items())
        deltas = next((b["effort_by_input"] for b in authors.values() if "effort_by_input" in b), None)
        dtxt = ""
        if deltas and "X" in deltas["inputs"]:
            dtxt = f" (δ = {deltas['delta'][deltas['inputs'].index('X')]:g} in surge)"
        paras.append(
            "**What the published savings are made of.** The authors' Simulink model takes the feed-forward "
            "rates (η̇_d, ν̇_d) from Simulink Derivative blocks, and a Derivative block outputs 0 at t = 0 and "
            "afterwards the difference quotient over the last major step. The model therefore starts with "
            "η̇_d = ν_d = ν̇_d = 0; over the first step the desired velocity jumps from 0 to its value, its "
            "difference quotient is a large desired acceleration, and the controller commands a force spike, "
            f"logged at the t = {h:g} s sample and counted in Eq. 27's sum with the weight h = {h:g} s. "
            f"This run reproduces those numerics (ode5 at h = {h:g} s, the controller evaluated at every "
            "stage, the Derivative-block feed-forward, the effort summed over the logged samples). The largest "
            f"single sample holds this share of SMC's h Σ fᵀf: {share}. SOSMC's (1 − δ) scaling{dtxt} cuts that "
            "sample before any feedback can answer, and where the sample is large, that is where most of the "
            "saving is made. Eq. 27 under the "
            f"authors' numerics, over the whole run and over the samples with t ≥ {EARLY_S:g} s: {whole}."
        )
        verdicts, misses = [], []
        for name, b in authors.items():
            pub = b.get("paper", {}).get("effort_improvement_pct")
            if pub is None:
                continue
            d = b["effort_improvement_pct"] - pub
            ok = abs(d) <= MATCH_PP
            verdicts.append(f"{name} {b['effort_improvement_pct']:.2f} % against {pub:g} % "
                            f"({d:+.2f} pp, {'a match' if ok else 'a miss'})")
            if not ok:
                misses.append((name, b, d))
        if verdicts:
            paras.append(
                f"**Against the published savings** (within ±{MATCH_PP:g} percentage points counts as a match), "
                f"under the authors' numerics: {_listing(verdicts)}."
            )
        for name, b, d in misses:
            why = NOT_KNOWN.get(name, "the paper does not give enough of this scenario's set-up to say why")
            extra = ""
            by = b.get("effort_by_input")
            if b["first_sample_share_pct"] < 10 and by and sum(by["smc"]):
                k = max(range(len(by["smc"])), key=lambda i: by["smc"][i])
                extra = (f" Here the start-up spike cannot carry the saving: the largest sample holds only "
                         f"{b['first_sample_share_pct']:.1f} % of SMC's effort, while the {by['inputs'][k]} input "
                         f"holds {100 * by['smc'][k] / sum(by['smc']):.0f} % of it as a sustained force, so Eq. 27 "
                         f"({b['effort_improvement_pct']:.2f} %) is close to its steady-state value "
                         f"({b['effort_improvement_after_1s_pct']:.2f} % after {EARLY_S:g} s).")
            elif d > 0:
                extra = (f" The mechanism is the same as on the other lawn-mower sizes (the largest sample holds "
                         f"{b['first_sample_share_pct']:.1f} % of SMC's effort; after {EARLY_S:g} s the saving "
                         f"is {b['effort_improvement_after_1s_pct']:.2f} %); the published saving is lower.")
            paras.append(f"**{name} misses by {d:+.2f} pp, unexplained.** {why[0].upper() + why[1:]}.{extra}")
        errs = []
        for name, b in authors.items():
            pub = b.get("paper", {})
            if "path_error_max_mm" in pub and "path_error_avg_mm" in pub:
                errs.append(
                    f"{name} peak {b['smc']['path_error_max_mm']:.1f} / {b['sosmc']['path_error_max_mm']:.1f} mm "
                    f"(published {pub['path_error_max_mm'][0]:g} / {pub['path_error_max_mm'][1]:g}), average "
                    f"{b['smc']['path_error_avg_mm']:.1f} / {b['sosmc']['path_error_avg_mm']:.1f} mm "
                    f"(published {pub['path_error_avg_mm'][0]:g} / {pub['path_error_avg_mm'][1]:g})")
        if errs:
            below = lambda blocks: [n for n in blocks if "path_error_max_mm" in blocks[n].get("paper", {})  # noqa: E731
                                    and blocks[n]["sosmc"]["path_error_max_mm"] < blocks[n]["smc"]["path_error_max_mm"]]
            pub_below = [n for n, b in authors.items() if "path_error_max_mm" in b.get("paper", {})
                         and b["paper"]["path_error_max_mm"][1] < b["paper"]["path_error_max_mm"][0]]
            yaw = [(n, b["smc"]["yaw_error_max_deg"], b["paper"]["yaw_error_max_deg"][0])
                   for n, b in authors.items() if "yaw_error_max_deg" in b.get("paper", {})]
            ytxt = ""
            if len(yaw) > 1:
                spread = lambda v: max(v) - min(v)  # noqa: E731
                ytxt = (" SMC's peak yaw error: " + _listing(f"{n} {y:.2f}° (published {p:g}°)" for n, y, p in yaw)
                        + f"; from path to path it spreads by {spread([y for _, y, _ in yaw]):.2f}° here and by "
                        f"{spread([p for _, _, p in yaw]):.2f}° in the paper.")
            paras.append(
                "**The tracking errors follow the same numerics.** SMC / SOSMC path errors under the authors' "
                f"numerics: {_listing(errs)}. SOSMC's peak path error is below SMC's on "
                f"{len(below(authors))} of {len(errs)} such paths under the authors' numerics, on "
                f"{len(below(exact))} under the exact numerics, and on {len(pub_below)} in the paper." + ytxt
            )
    totals = _listing(f"{n} {b['effort_improvement_pct']:.2f} % (after {EARLY_S:g} s: "
                      f"{b.get('effort_improvement_after_1s_pct', float('nan')):.2f} %)" for n, b in exact.items())
    max_share = max((b.get("first_sample_share_pct", 0.0) for b in exact.values()), default=0.0)
    bounds = _listing(f"{n} {v:.1f} %" for n, b in exact.items() for v in [_open_loop_bound(b)] if v is not None)
    negative = [n for n, b in exact.items() if b.get("effort_improvement_after_1s_pct", 0.0) < 0]
    early = [n for n, b in exact.items()
             if b.get("effort_improvement_after_1s_pct", b["effort_improvement_pct"]) < 0.5 * b["effort_improvement_pct"]]
    late_authors = ""
    if authors:
        la = [b["effort_improvement_after_1s_pct"] for b in authors.values()]
        late_authors = (f" Over the same samples the authors' numerics give {min(la):.2f} to {max(la):.2f} %: "
                        "the published savings are the start-up spike plus a steady-state saving of this size.")
    paras.append(
        "**The steady-state saving is what the exact numerics measure.** With the feed-forward computed "
        f"exactly (RK4 at h = {summary.get('settings', {}).get('dt', 0.01):g} s, the exact derivatives of the "
        f"reference) there is no start-up spike: the largest single step holds at most {max_share:.1f} % of SMC's "
        f"effort. Eq. 27 is then {totals}. What is left is the saving of the closed loop itself, what SOSMC "
        "gives up in tracking when every input is scaled by (1 − δ): the SMC feedback wins back most of the force "
        "it is denied, because the vehicle still needs it. Scaling the SMC force history by (1 − δ) with no "
        f"feedback reply would save {bounds}; the closed loop keeps only part of that."
        + (f" On {', '.join(early)} most of what it keeps is made in the first second, where the start from "
           "rest needs the largest forces." if early else "")
        + (f" Over the samples with t ≥ {EARLY_S:g} s SOSMC even spends more than SMC on {', '.join(negative)}."
           if negative else "")
        + late_authors
    )
    return paras


def explanation(summary: dict, ablation: dict, extras: dict) -> list[str]:
    """Paragraphs explaining the gaps, each backed by a number measured in this run."""
    paras = numerics_explanation(summary)
    shares = [r["costate_share"] for modes in ablation.values() for m, r in modes.items() if m != "none"]
    spread = max(abs(modes["windowed"]["improvement"] - modes["none"]["improvement"]) for modes in ablation.values()) if ablation else 0.0
    if shares:
        paras.append(
            f"**The costate barely acts.** Across the scenarios the costate part of the SOSMC step, "
            f"δ ⊙ BᵀM⁻ᵀP₁, is at most {100 * max(shares):.2g} % of the applied force (rms), and the "
            f"windowed, receding and no-costate variants differ in effort improvement by at most {spread:.2g} "
            "percentage points. With Q = 2 I and a mass matrix of 500–1800 kg (kg m²), M⁻¹P₁ is tiny, so "
            "SOSMC reduces to f = (I − δ U) f_SMC under either numerics."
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
            "**In depth the steady-state effort is set by the plant, not the controller.** The pitch moment "
            f"carries {100 * share:.0f} % of SMC's effort (exact numerics): a sustained moment against the "
            "plant's restoring (296.1 + 314.2) sin(θ) N m, which both controllers must deliver. SOSMC saves only "
            f"by settling lower, at θ = {th_sos:.2f}° against SMC's {th_smc:.2f}° (target 20°), where less "
            f"moment is needed: (sin ratio)² = {ratio:.3f}, i.e. {100 * (1 - ratio):.1f} % less, and the pitch "
            f"input's measured saving is {saved:.1f} %. A {depth.get('paper', {}).get('effort_improvement_pct', 20):g} % "
            "saving would need the vehicle to give up "
            "several degrees of pitch, which the sliding term with λ_M = 3 does not allow on this plant."
        )
    if extras:
        diffs = ", ".join(
            f"{name} {summary['scenarios'][name]['effort_improvement_pct']:.2f} → {e['improvement']:.2f} %"
            for name, e in extras.items()
        )
        dt = next(iter(extras.values()))["dt"]
        paras.append(
            f"**The step alone does not make the saving.** RK4 with exact derivatives at the authors' step "
            f"h = {dt:g} s instead of {summary['settings'].get('dt', 0.01):g} s changes Eq. 27 only a little: "
            f"{diffs}. It is the Derivative-block feed-forward at that step that makes the start-up spike."
        )
    paras.append(
        "**What the paper does not give.** " + ("Beside the set-ups named above, the" if summary.get("authors_numerics")
                                                 else "The") + " paper's text omits S₂ for depth and "
        "lawn-mower (taken as I, as for heading), the initial states, the costate's boundary handling and the "
        "authors' own plant details (the authors kept roll in a 6-DOF plant and overwrote φ = p = 0; here roll "
        "is removed, which shifts sway terms by under 1 %). No constant was tuned to match any published "
        "number."
    )
    return paras


# --------------------------------------------------------------------------- rendering
STYLE = """
:root{color-scheme:light}
body{font:15px/1.55 system-ui,-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif;color:#1d2430;
  background:#fff;max-width:1040px;margin:2.5em auto;padding:0 1.25em}
h1{font-size:1.7em;line-height:1.25;margin:0 0 .6em}
h2{font-size:1.3em;margin:2em 0 .5em;padding-bottom:.2em;border-bottom:1px solid #dde2ea}
h3{font-size:1.1em;margin:1.6em 0 .4em}
p{margin:.6em 0}
code{font:13px ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;background:#f2f4f7;padding:0 .25em;
  border-radius:3px}
.eq{text-align:center;font-size:1.08em;margin:1em 0;font-family:"Cambria Math","STIX Two Math",
  "Latin Modern Math","DejaVu Serif",Georgia,serif}
.table{overflow-x:auto;margin:.8em 0 1.4em}
table{border-collapse:collapse;font-size:13px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d5dae2;padding:4px 9px;text-align:left;vertical-align:top}
td{white-space:nowrap}
td.num{text-align:right}
thead th{background:#eef1f5;font-weight:600;vertical-align:bottom}
tbody tr:nth-child(even){background:#f8f9fb}
tbody tr:hover{background:#eef4ff}
figure{margin:1.8em 0;text-align:center}
figure img{max-width:100%;height:auto;border:1px solid #e6e9ee}
figcaption{max-width:820px;margin:.5em auto 0;font-size:13.5px;color:#465062;text-align:left}
"""

_NUMBER = re.compile(r"^[+−-]?(\d[\d.,]*(e[+-]?\d+)?|—)$")
_SUBSCRIPT = re.compile(r"(?<![\w\u0307])([A-Za-zηνλδθψ]\u0307?)_([A-Za-z0-9]+)")


def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _html_table(header, rows) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f'<td class="num">{html.escape(c)}</td>' if _NUMBER.match(c)
                                    else f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<div class="table"><table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table></div>'


def _md_inline_to_html(text: str) -> str:
    """**bold**, *italic*, `code` and x_sub (one-letter symbols with a subscript: E_SMC, η̇_d) as HTML."""
    t = html.escape(text)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)
    t = re.sub(r"(?<![*\w])\*([^*\s][^*]*?)\*(?![*\w])", r"<em>\1</em>", t)
    return _SUBSCRIPT.sub(r"\1<sub>\2</sub>", t)


def _is_numerics_figure(path) -> bool:
    return Path(path).stem.startswith("numerics_")


def figure_caption(path) -> str:
    """What a figure shows: the caption stored in the PNG by :mod:`sosmc.io.figures`, else a plain fallback."""
    from .figures import caption

    return caption(path) or f"Figure {Path(path).stem.replace('_', ' ')}."


def write_report(out: Path, summary: dict, ablation: dict, extras: dict, figures: list[Path]) -> None:
    out = Path(out)
    s = summary["settings"]
    a = s.get("authors_numerics")
    sav_h = ["scenario", "paper (%)", "exact numerics (%)", "exact − paper (pp)"] + (
        ["authors' numerics (%)", "authors' − paper (pp)"] if a else [])
    comp_h = ["scenario", "quantity", "controller", "paper", "exact numerics", "exact / paper"] + (
        ["authors' numerics", "authors' / paper"] if a else [])
    num_h = ["scenario", "source", "effort improvement (%)", f"after {EARLY_S:g} s (%)", "first-sample share (%)",
             "path max SMC (mm)", "path max SOSMC (mm)", "path avg SMC (mm)", "path avg SOSMC (mm)"]
    met_h = ["scenario", "numerics", "controller"] + [_header(k) for k in METRICS]
    abl_h = ["scenario", "costate", "SOSMC effort (N²\u00a0s)", "improvement (%)", "path avg (mm)", "path max (mm)",
             "costate share of f (%)"]
    width = len(comp_h)
    numerics_txt = (f"; authors' numerics: {a.get('integrator', 'ode5')}, h = {a.get('dt')} s, control "
                    f"{a.get('control', '')}, feed-forward from {a.get('feedforward', '')}, effort = "
                    f"{a.get('effort', '')}" if a else "")
    blocks = [
        ("h1", "sosmc reproduction of Sarkar et al., robust energy efficient AUV controller"),
        ("p", f"sosmc {summary['sosmc_version']}; exact numerics: RK4, h = {s.get('dt')} s, exact derivatives of "
              f"the reference{numerics_txt}; SOSMC costate '{s.get('costate')}'; plant uncertainty "
              f"'{s.get('uncertainty')}'; wall time {summary.get('wall_time_s', 0):.1f} s."),
        ("p", ("Two numerics run every scenario. " if a else "This run used the exact numerics only "
               "(`--numerics exact`); `sosmc reproduce` without it adds the authors'. ") + "*Exact* (the package's default) integrates the closed loop with "
              "RK4 and feeds forward the exact derivatives of the reference. *Authors'* reproduces the numerics of "
              "the authors' Simulink model: the Dormand-Prince ode5 solver at its fixed step, the controller "
              "evaluated at every solver stage, the feed-forward rates from Simulink Derivative blocks and the "
              "effort summed over the logged samples. The energy saving of SOSMC over SMC is the paper's Eq. 27,"),
        ("eq", "ΔE = (E_SMC − E_SOSMC) / E_SMC × 100 %,\u2003\u2003E = h Σₖ fₖᵀ fₖ,"),
        ("p", "the sum running over the steps (exact) or the logged samples (authors'), f the applied forces and "
              f"moments and h the step. 'After {EARLY_S:g} s' is ΔE over the samples with t ≥ {EARLY_S:g} s "
              "only; 'first-sample share' is the share of SMC's E held by its largest single sample (a 0.1 s "
              "sample under the authors' numerics, one RK4 step under the exact ones)."),
        ("h2", "The published savings beside both numerics" if a else "The published savings beside this run"),
        ("table", (sav_h, [r[:len(sav_h)] for r in saving_rows(summary)])),
        ("h2", "Published, authors' numerics and exact numerics" if a else "Published and exact numerics"),
        ("table", (num_h, numerics_rows(summary))),
        ("h2", "Every published tracking number beside both numerics" if a else "Every published tracking number"),
        ("p", "Each row's unit is in its quantity; the last columns are the ratio of this run's value to the "
              "paper's."),
        ("table", (comp_h, [r[:width] for r in comparison_rows(summary)])),
        ("h2", "Every metric of this run"),
        ("table", (met_h, metric_rows(summary))),
        ("h2", "Costate-mode ablation (SOSMC, exact numerics; improvement against the same SMC run)"),
        ("table", (abl_h, ablation_rows(ablation))),
        ("h2", "Why the reproduction differs"),
    ]
    blocks += [("p", p) for p in explanation(summary, ablation, extras)]
    numerics_figs = [f for f in figures if _is_numerics_figure(f)]
    if numerics_figs:
        blocks.append(("h2", "Exact against the authors' numerics"))
        blocks += [("img", f) for f in numerics_figs]
    paper_figs = [f for f in figures if not _is_numerics_figure(f)]
    if paper_figs:
        blocks.append(("h2", "The paper's figures, exact numerics"))
        blocks += [("img", f) for f in paper_figs]

    md, body = [], []
    for kind, content in blocks:
        if kind in ("h1", "h2", "h3"):
            md.append("#" * int(kind[1]) + f" {content}\n")
            body.append(f"<{kind}>{html.escape(content)}</{kind}>")
        elif kind == "p":
            md.append(_pretty(content) + "\n")
            body.append(f"<p>{_md_inline_to_html(_pretty(content))}</p>")
        elif kind == "eq":
            md.append(f"> {content}\n")
            body.append(f'<p class="eq">{_md_inline_to_html(content)}</p>')
        elif kind == "table":
            md.append(_md_table(*content) + "\n")
            body.append(_html_table(*content))
        elif kind == "img":
            rel = Path(content).relative_to(out).as_posix()
            text = figure_caption(content)
            md.append(f"![{text}]({rel})\n\n*{text}*\n")
            data = base64.b64encode(Path(content).read_bytes()).decode()
            body.append(f'<figure><img alt="{html.escape(text)}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{_md_inline_to_html(text)}</figcaption></figure>")
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'><title>sosmc reproduction</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>\n")
    atomic_write_text(out / "report.md", "\n".join(md))
    atomic_write_text(out / "report.html", page)
