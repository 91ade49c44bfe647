"""``sosmc energy``: SMC and SOSMC under the realism conditions, their electrical energy metered
(:mod:`sosmc.studies.energy`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..errors import SosmcError
from ..studies.energy import CONDITIONS, RUNS_BOUND, divergence_line, make_spec, run_energy
from ._options import defaults, out_path
from .app import app, check_output_folder, console, err_console, user_errors

_D = defaults(make_spec)


def _ci(d: dict, fmt: str = ".4g", sign: bool = False) -> str:
    if d["mean"] is None:
        return "-"
    f = ("+" if sign else "") + fmt
    text = format(d["mean"], f)
    if d["ci95"][0] is not None:  # Student t: symmetric about the mean
        text += f" ± {format(0.5 * (d['ci95'][1] - d['ci95'][0]), fmt.lstrip('+'))}"
    return text


def results_table(summary: dict) -> Table:
    """Per condition: SMC and SOSMC energy, endurance and average path error (mean ± the 95 % CI's half-width), and
    the paired SOSMC - SMC differences Δ (energy, endurance in minutes, path error)."""
    sc = summary["scenario"]
    table = Table(title=f"{sc['name']}: energy study, {sc['t_final_s']:g} s per run, dt = {sc['dt_s']:g} s "
                        "(mean ± 95 % CI half-width)")
    for name, justify in (("condition", "left"), ("n", "right"), ("", "left"), ("energy (Wh)", "right"),
                          ("endurance (h)", "right"), ("path avg (mm)", "right")):
        table.add_column(name, justify=justify)
    for c, per in summary["statistics"].items():
        n = str(summary["conditions"][c]["n"])
        for j, (k, st) in enumerate(per.items()):
            table.add_row(c if j == 0 else "", n if j == 0 else "", k.upper(), _ci(st["energy_Wh"]),
                          _ci(st["endurance_h"]), _ci(st["path_error_avg_mm"]))
        if c in summary["paired"]:
            g = summary["paired"][c]
            change = {"mean": None if g["energy_saved_Wh"]["mean"] is None else -g["energy_saved_Wh"]["mean"],
                      "ci95": [None if v is None else -v for v in g["energy_saved_Wh"]["ci95"][::-1]]}
            table.add_row("", "", "Δ", _ci(change, ".3g", sign=True),
                          f"{_ci(g['endurance_added_min'], '.3g', sign=True)} min",
                          _ci(g["path_error_avg_change_mm"], ".3g", sign=True), end_section=True)
        else:
            table.rows[-1].end_section = True
    return table


@app.command()
@user_errors
def energy(
    scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file (its vehicle needs "
                                   "[[thrusters]])"),
    conditions: str = typer.Option(_D["conditions"], "--conditions",
                                   help=f"comma list of {', '.join(CONDITIONS)} (docs/studies.md)"),
    runs: int = typer.Option(_D["runs"], "--runs", "-n", help=f"draws of each random condition, 1..{RUNS_BOUND} "
                             "(ideal and thrusters have nothing random and run once)"),
    seed: int = typer.Option(_D["seed"], help="seed, 0 <= seed < 2**63: draw i uses fold_in(PRNGKey(seed), i), "
                             "the same for SMC and SOSMC"),
    controller: str = typer.Option(_D["controller"], "--controller", "-c", help="smc | sosmc | both"),
    t_final: Optional[float] = typer.Option(None, "--t-final", help="simulated time (s); default: the scenario's"),
    dt: Optional[float] = typer.Option(None, help="RK4 step (s); default: the scenario's"),
    out: Path = typer.Option(..., "--out", "-o", parser=out_path, metavar="<path>",
        help="output folder: energy.parquet, summary.json, figures/"),
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the figures"),
) -> None:
    """Energy study: SMC and SOSMC under ideal, thrusters, current, noise and all; Wh, endurance, tracking."""
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    spec = make_spec(scenario, conditions=conditions, runs=runs, seed=seed, controller=controller, t_final=t_final,
                     dt=dt)
    check_output_folder(out)
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=err_console, transient=True,
                  disable=not err_console.is_terminal) as bar:
        task = bar.add_task(f"{spec.scenario}", total=None)

        def progress(done, total, label):
            bar.update(task, total=total, completed=done,
                       description=f"{spec.scenario} {label} (compiles, then runs)" if label else spec.scenario)

        summary = run_energy(spec, out, figures=not no_figures, progress=progress)
    wall = time.perf_counter() - t0
    diverged = divergence_line(summary)
    if diverged:
        raise SosmcError(f"runs diverged: {diverged}; their rows in '{out / 'energy.parquet'}' have failed = true "
                         "and no metrics (summary.json leaves them out); try a smaller --dt or a shorter --t-final")
    console.print(results_table(summary))
    once = [c for c, d in summary["conditions"].items() if not d["random"]]
    if once:
        console.print(f"{', '.join(once)}: nothing random, run once (n = 1), no confidence interval", highlight=False)
    if summary["paired"]:  # both controllers ran: the table has Δ rows
        console.print(f"Δ = SOSMC - SMC on the same draws (negative energy: SOSMC saves); {wall:.1f} s",
                      highlight=False)
    else:  # one controller ran: no pair, no difference
        console.print(f"{spec.controllers[0].upper()} only, no paired difference (--controller both runs SMC and "
                      f"SOSMC on the same draws); {wall:.1f} s", highlight=False)
    console.print(f"wrote {out / 'energy.parquet'}, {out / 'summary.json'}"
                  + ("" if no_figures else f" and {out / 'figures'}/"), highlight=False)
