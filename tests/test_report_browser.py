"""The reproduction report as a reader sees it: captions, units, legends, and the page in a real browser.

A small report is built from short runs (4 s, exact numerics) of the headline lawn-mower, with every figure
they make: Figs. 8-10, the lawn-mower sizes and the four numerics figures.
The browser tests render report.html in headless Chromium (Debian's ``chromium-headless-shell`` in CI) and
are skipped, saying so, where no Chromium binary is on PATH.
"""

from __future__ import annotations

import html.parser
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_hex

import sosmc
from sosmc.io import figures as figs
from sosmc.io.report import write_report
from sosmc.io.scenarios import load_scenario
from sosmc.sim.metrics import effort_improvement
from sosmc.studies.reproduce import force_series, scenario_block
from sosmc.studies.run import execute, plan

SCENARIOS = ("lawnmower_25x15",)
T_FINAL = 4.0
BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _legend_gaps(fig) -> list[str]:
    """Panels of ``fig`` where SMC and SOSMC share axes but no legend names them.

    A panel is covered by its own legend, by a figure legend, or by a legend panel (an axes drawn
    without axis) of the same figure; every SMC- and SOSMC-coloured line must carry a label it shows.
    """
    shown = {t.get_text() for leg in fig.legends for t in leg.get_texts()}
    shown |= {t.get_text() for ax in fig.axes if ax.get_legend() is not None and not ax.axison
              for t in ax.get_legend().get_texts()}
    gaps = []
    for ax in fig.axes:
        colours = {}
        for line in ax.get_lines():
            colours.setdefault(to_hex(line.get_color()), []).append(line.get_label())
        smc, sos = (colours.get(to_hex(c), []) for c in (figs.SMC, figs.SOSMC))
        if not (smc and sos):
            continue
        own = {t.get_text() for t in ax.get_legend().get_texts()} if ax.get_legend() is not None else set()
        missing = [lab for lab in smc + sos if lab.startswith("_") or lab not in own | shown]
        if missing:
            gaps.append(f"{fig.get_suptitle()} / {ax.get_title()}: {missing}")
    return gaps


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """out folder of a small report; ``legend_gaps`` lists what :func:`_legend_gaps` found in each figure."""
    out = tmp_path_factory.mktemp("report")
    summary = {"sosmc_version": sosmc.__version__, "scenarios": {}}
    datasets, series, ablation = {}, {}, {}
    for name in SCENARIOS:
        scn = load_scenario(name).replace(t_final=T_FINAL)
        smc, sos = (execute(plan(scn, controller=c, record_every=5)) for c in ("smc", "sosmc"))
        summary["settings"] = {"dt": scn.dt, "costate": scn.gains.costate, "uncertainty": scn.uncertainty}
        summary["scenarios"][name] = scenario_block(scn, smc, sos)
        ablation[name] = {mode: dict(effort=sos.metrics["effort"], path_avg=sos.metrics["path_error_avg_mm"],
                                     improvement=effort_improvement(smc.metrics["effort"], sos.metrics["effort"]),
                                     path_max=sos.metrics["path_error_max_mm"], costate_share=0.0)
                          for mode in ("windowed", "none")}
        datasets[name] = (smc.dataset(), sos.dataset())
        series[name] = {"exact": {"smc": force_series(smc), "sosmc": force_series(sos)}}
    gaps = {}
    save = figs._save

    def checked_save(fig, path, caption):
        gaps[Path(path).name] = _legend_gaps(fig)
        return save(fig, path, caption)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figs, "_save", checked_save)
        files = figs.paper_figures(datasets, out / "figures") + figs.numerics_figures(series, out / "figures")
    write_report(out, summary, ablation, {}, files)
    shown = sorted(files, key=lambda f: not f.stem.startswith("numerics_"))  # the report's order
    return {"out": out, "files": shown, "legend_gaps": gaps}


class _Page(html.parser.HTMLParser):
    """The figures (alt, caption) and tables (header, rows) of report.html."""

    def __init__(self):
        super().__init__()
        self.figures, self.tables, self.images = [], [], 0
        self._text, self._where = None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images += 1
            self.figures.append({"alt": a.get("alt", ""), "caption": None})
        elif tag == "figcaption":
            self._text = []
        elif tag == "table":
            self.tables.append({"header": [], "rows": []})
        elif tag == "tr" and self.tables:
            self._where = []
        elif tag in ("th", "td"):
            self._text = []

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if tag == "figcaption":
            self.figures[-1]["caption"] = "".join(self._text).strip()
            self._text = None
        elif tag in ("th", "td"):
            self._where.append(("".join(self._text).strip(), tag))
            self._text = None
        elif tag == "tr" and self._where is not None:
            cells = self._where
            if all(kind == "th" for _, kind in cells):
                self.tables[-1]["header"] = [c for c, _ in cells]
            else:
                self.tables[-1]["rows"].append([c for c, _ in cells])
            self._where = None


def _page(out: Path) -> _Page:
    p = _Page()
    p.feed((out / "report.html").read_text(encoding="utf-8"))
    return p


# --------------------------------------------------------------------------- what a reader reads
def test_every_figure_has_a_caption_saying_what_it_shows(report):
    page = _page(report["out"])
    stems = {f.stem for f in report["files"]}
    assert len(page.figures) == len(report["files"]) >= 8  # Figs. 8-10, the sizes, the numerics figures
    captions = [f["caption"] for f in page.figures]
    for fig, stem in zip(page.figures, (f.stem for f in report["files"])):
        cap = fig["caption"]
        assert cap and fig["alt"].replace("_", "") == cap, stem  # the caption shows E_SMC as E<sub>SMC</sub>
        assert not any(s in cap or s.replace("_", " ") in cap for s in stems), f"{stem}: caption names a file: {cap}"
        assert ".png" not in cap and len(cap.split()) >= 12, f"{stem}: not a sentence: {cap}"
        assert cap.rstrip().endswith("."), f"{stem}: {cap}"
    assert len(set(captions)) == len(captions), "two figures share a caption"
    # the controller figures say which controllers they compare
    for cap, f in zip(captions, report["files"]):
        if f.stem.startswith(("fig0", "fig1", "lawnmower_sizes", "numerics_spike")):
            assert "SMC against SOSMC" in cap, f"{f.stem}: {cap}"


def test_report_md_puts_each_caption_in_italics_under_its_image(report):
    md = (report["out"] / "report.md").read_text(encoding="utf-8")
    found = re.findall(r"!\[(.+?)\]\((figures/[^)]+\.png)\)\n\n\*(.+?)\*\n", md)
    assert [rel for _, rel, _ in found] == [f.relative_to(report["out"]).as_posix() for f in report["files"]]
    for alt, rel, italic in found:
        assert alt == italic and Path(rel).stem not in italic


UNIT_IN_CELL = re.compile(r"^[+\-−]?\d[\d.,]*(e[+-]?\d+)?\s*(pp|x|×|%|mm|deg|°|N|N m|J|s|N\^2 s|N²\s?s)$")


def test_table_headers_carry_the_units_and_the_cells_only_numbers(report):
    page = _page(report["out"])
    assert len(page.tables) >= 4
    for table in page.tables:
        header, rows = table["header"], table["rows"]
        assert rows and all(len(r) == len(header) for r in rows), header
        for j, h in enumerate(header):
            column = [r[j] for r in rows]
            stray = [c for c in column if UNIT_IN_CELL.match(c)]
            assert not stray, f"column '{h}' repeats a unit in its cells: {stray[:3]}"
            unit = re.search(r"\(([^()]+)\)$", h)
            if unit:  # a column with its unit in the header holds numbers (or — where there is none)
                bad = [c for c in column if not re.fullmatch(r"[+\-−]?(\d[\d.,]*(e[+-]?\d+)?|—)", c)]
                assert not bad, f"column '{h}': {bad[:3]}"
        assert not any("_" in h for h in header), f"raw key in a header: {header}"


def test_equations_are_readable_unicode_not_source_markup(report):
    text = (report["out"] / "report.html").read_text(encoding="utf-8")
    body = re.sub(r'src="data:[^"]+"', "", text)
    assert "ΔE = (E<sub>SMC</sub> − E<sub>SOSMC</sub>) / E<sub>SMC</sub>" in body
    for raw in ("f'f", "\\frac", "\\Sigma", "$", "N^2", "**", "`"):
        assert raw not in body, raw


def test_every_figure_where_smc_and_sosmc_share_axes_has_a_legend(report):
    gaps = report["legend_gaps"]
    assert {"fig08_lawnmower_path.png", "fig10_lawnmower_effort.png", "lawnmower_sizes.png",
            "numerics_spike_lawnmower_25x15.png"} <= set(gaps)
    assert not {k: v for k, v in gaps.items() if v}


def test_the_legend_check_finds_a_panel_without_a_legend():
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2)
    for ax in axs:
        ax.plot([0, 1], color=figs.SMC, label="SMC")
        ax.plot([1, 0], color=figs.SOSMC, label="SOSMC")
    axs[1].legend()  # the key on one panel only, as Fig. 10 had it
    assert len(_legend_gaps(fig)) == 1
    fig.legend(*axs[1].get_legend_handles_labels())
    assert _legend_gaps(fig) == []
    plt.close(fig)


# --------------------------------------------------------------------------- in a real browser
def _browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no headless Chromium on PATH (tried " + ", ".join(BROWSERS) + "); "
                "install Debian's chromium-headless-shell to run the browser checks")


@pytest.fixture(scope="module")
def browser() -> str:
    """The Chromium binary (skips before the report is built when there is none)."""
    return _browser()


def _chromium(browser: str, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


CHECK = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0);
  const out = document.createElement('pre');
  out.id = 'image-check';
  out.textContent = `loaded=${ok.length} broken=${imgs.length - ok.length} widths=${ok.map(i => i.naturalWidth).join(',')}`;
  document.body.appendChild(out);
});
</script>"""


def _image_check(browser: str, tmp_path: Path, page: Path) -> dict:
    probe = tmp_path / f"probe_{page.name}"
    probe.write_text(page.read_text(encoding="utf-8").replace("</body>", CHECK + "</body>"), encoding="utf-8")
    res = _chromium(browser, tmp_path, "--dump-dom", "--virtual-time-budget=5000", probe.as_uri())
    m = re.search(r'<pre id="image-check">loaded=(\d+) broken=(\d+) widths=([\d,]*)</pre>', res.stdout)
    assert m, f"the page did not report its images (exit {res.returncode}): {res.stderr[-800:]}"
    return {"loaded": int(m[1]), "broken": int(m[2]), "widths": [int(w) for w in m[3].split(",") if w]}


def test_every_image_loads_in_headless_chromium(browser, report, tmp_path):
    from PIL import Image

    seen = _image_check(browser, tmp_path, report["out"] / "report.html")
    assert seen["broken"] == 0
    assert seen["loaded"] == len(report["files"])
    assert seen["widths"] == [Image.open(f).width for f in report["files"]]  # decoded, at their own size


def test_the_image_check_sees_a_broken_image(browser, report, tmp_path):
    page = (report["out"] / "report.html").read_text(encoding="utf-8")
    broken = tmp_path / "broken.html"
    broken.write_text(page.replace('src="data:image/png;base64,', 'src="data:image/png;base64,AAAA', 1),
                      encoding="utf-8")
    seen = _image_check(browser, tmp_path, broken)
    assert seen["broken"] == 1 and seen["loaded"] == len(report["files"]) - 1


def test_the_screenshot_is_a_rendered_page(browser, report, tmp_path):
    from PIL import Image

    shot = tmp_path / "report.png"
    res = _chromium(browser, tmp_path, f"--screenshot={shot}", "--window-size=1280,2400",
                    (report["out"] / "report.html").as_uri())
    assert shot.is_file(), res.stderr[-800:]
    im = Image.open(shot).convert("L")
    assert im.size == (1280, 2400)
    a = np.asarray(im)
    # text and tables: a light page with dark ink in it, inside the max-width column (the margins stay white)
    assert a.mean() > 200 and (a < 100).mean() > 0.005
    ink = np.where((a < 100).any(axis=0))[0]
    assert ink.min() > 40 and ink.max() < 1280 - 40
