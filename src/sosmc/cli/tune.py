"""``sosmc tune``: the per-input delta of least effort meeting error bounds (:mod:`sosmc.studies.tune`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..control.smc import COSTATE_MODES
from ..errors import SosmcError
from ..io.summaries import tune_lines
from ..studies.tune import tune as run_tune
from ._options import defaults, out_path, progress_bar
from .app import app, check_output_file, console, user_errors

_D = defaults(run_tune)


@app.command()
@user_errors
def tune(
    scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file"),
    path_error_mm: float = typer.Option(..., "--path-error-mm", help="bound on the time-average path error (mm)"),
    peak_path_error_mm: Optional[float] = typer.Option(None, "--peak-path-error-mm", help="bound on the peak (mm)"),
    yaw_error_deg: Optional[float] = typer.Option(None, "--yaw-error-deg", help="bound on the average yaw error"),
    robust: int = typer.Option(_D["robust"], "--robust", help="also meet the bounds on N random plants (the 'random' set, docs/uncertainty.md)"),
    costate: Optional[str] = typer.Option(None, "--costate", help="windowed | receding | none"),
    dt: float = typer.Option(_D["dt"], "--dt",
                             help="RK4 step of the search (the result is re-checked at the scenario's)"),
    out: Path = typer.Option(..., "--out", "-o", parser=out_path, metavar="<path>", help="the tuned scenario (.toml)"),
) -> None:
    """Per-input delta of least effort meeting the error bounds (batched pattern search, fresh re-check)."""
    from ..io.scenarios import load_scenario

    if out.suffix != ".toml":
        raise SosmcError(f"--out '{out}' should end in .toml")
    check_output_file(out)
    if Path(scenario).is_file() and out.resolve() == Path(scenario).resolve():
        raise SosmcError(f"--out '{out}' is the scenario being tuned; write the tuned one to another file")
    if costate is not None and costate not in COSTATE_MODES:
        raise SosmcError(f"unknown costate mode '{costate}'; choose from {', '.join(COSTATE_MODES)}")
    scn = load_scenario(scenario)
    with progress_bar() as bar:
        task = bar.add_task("tuning")
        tr = run_tune(scn, path_error_mm=path_error_mm, peak_path_error_mm=peak_path_error_mm,
                      yaw_error_deg=yaw_error_deg, robust=robust, costate=costate, dt=dt,
                      progress=lambda m: bar.update(task, description=m))
    tr.scenario.write(out)
    console.print(f"tuned {scn.name} (bounds met in a fresh simulation at dt = {scn.dt:g} s):", highlight=False)
    for line in tune_lines(tr):
        console.print(line, highlight=False)
    console.print(f"wrote {out} (run it with: sosmc run {out})")
