"""``sosmc frontier``: effort-accuracy frontiers and the efficiency gap (:mod:`sosmc.studies.frontier`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..control.smc import COSTATE_MODES
from ..errors import SosmcError
from ..io.summaries import optimum_lines
from ..studies.frontier import frontier, frontier_study
from ..studies.optimal import METHODS, SOLVER_DEFAULTS
from ._options import csv, defaults, out_path, parse_floats, progress_bar, split_list
from .app import app, check_output_folder, console, user_errors

_F, _S = defaults(frontier), defaults(frontier_study)


@app.command(name="frontier")
@user_errors
def frontier_command(
    scenarios: list[str] = typer.Argument(..., help="scenario names or .toml files"),
    out: Path = typer.Option(Path("frontier"), "--out", "-o", parser=out_path, metavar="<path>", help="output folder"),
    dt: float = typer.Option(_S["dt"], "--dt", help="RK4 step of the SMC/SOSMC sweeps (s)"),
    delta_scales: str = typer.Option(csv(_F["delta_scales"]), "--delta-scales",
                                     help="scales on the paper's delta for the SOSMC sweeps (0 = SMC)"),
    lambda_scales: str = typer.Option(csv(_F["lambda_scales"]), "--lambda-scales",
                                      help="scales (> 0) on the switching gains lambda for the SMC sweep"),
    q_scales: str = typer.Option(csv(_F["q_scales"]), "--q-scales", help="Q/U ratios (scale on Q) of the optimum"),
    costates: str = typer.Option(csv(_F["costates"]), "--costates",
                                 help="costate modes swept for SOSMC: windowed, receding, none"),
    controllers: str = typer.Option(csv(_F["controllers"]), "--controllers",
                                    help="controller families: smc, sosmc, pid, nmpc"),
    bandwidth_scales: str = typer.Option(csv(_F["bandwidth_scales"]), "--bandwidth-scales",
                                         help="scales (> 0) on the PID's default bandwidth for the PID sweep"),
    nmpc_scales: str = typer.Option(csv(_F["nmpc_scales"]), "--nmpc-scales",
                                    help="Q/U ratios (scale on the scenario's Q) of the NMPC sweep"),
    opt_dt: float = typer.Option(_F["opt_dt"], "--opt-dt", help="RK4 step and force grid of the optimum (s)"),
    opt_method: str = typer.Option(_F["opt_method"], "--opt-method", help="solver of the optimum: ddp | lbfgs"),
    opt_maxiter: Optional[int] = typer.Option(
        None, "--opt-maxiter", help=f"iteration cap per Q scale (default {SOLVER_DEFAULTS['ddp'].maxiter} ddp, "
                                    f"{SOLVER_DEFAULTS['lbfgs'].maxiter} lbfgs)"),
    tune_delta: bool = typer.Option(_S["tune_delta"], "--tune/--no-tune",
                                    help="also tune delta for the paper-delta SOSMC's average path error"),
    report: bool = typer.Option(_S["report"], "--report/--no-report", help="write DIR/report.md"),
) -> None:
    """Effort-accuracy frontiers (SMC, SOSMC per costate mode, PID, NMPC, optimum) with the efficiency gap; Parquet + PNG."""
    from ..io.scenarios import load_scenario
    from ..studies.extras import require

    require("pyarrow", "sosmc frontier (frontier.parquet)")
    check_output_folder(out)
    if opt_method not in METHODS:
        raise SosmcError(f"unknown --opt-method '{opt_method}'; choose from {', '.join(METHODS)}")
    if opt_maxiter is not None and opt_maxiter < 1:
        raise SosmcError("--opt-maxiter must be >= 1")
    ds = parse_floats(delta_scales, "--delta-scales")
    ls = parse_floats(lambda_scales, "--lambda-scales", positive=True)
    qs = parse_floats(q_scales, "--q-scales", positive=True)
    bs = parse_floats(bandwidth_scales, "--bandwidth-scales", positive=True)
    ns = parse_floats(nmpc_scales, "--nmpc-scales", positive=True)
    ctl = split_list(controllers, "--controllers", "controller")
    cs = split_list(costates, "--costates", "costate mode")
    for c in cs:
        if c not in COSTATE_MODES:
            raise SosmcError(f"unknown costate mode '{c}'; choose from {', '.join(COSTATE_MODES)}")
    scns = [load_scenario(s) for s in scenarios]
    with progress_bar() as bar:
        task = bar.add_task("starting")
        study = frontier_study(scns, out, dt=dt, tune_delta=tune_delta, report=report,
                               progress=lambda msg: bar.update(task, description=msg), delta_scales=ds,
                               lambda_scales=ls, costates=cs, q_scales=qs, opt_dt=opt_dt, opt_method=opt_method,
                               opt_maxiter=opt_maxiter, controllers=ctl, bandwidth_scales=bs, nmpc_scales=ns)
    for res in study.results:
        console.print(f"[bold]{res.scenario}[/bold]: efficiency gap (effort / optimal effort at equal "
                      "RMS path error, at scale 1: paper's delta and lambda, PID's default bandwidth; NMPC at "
                      "the Q/U scale nearest the paper's SOSMC in RMS path error):", highlight=False)
        for fam, g in res.gaps.items():
            console.print(f"  {fam:<16} {g:.3f}" if np.isfinite(g) else
                          f"  {fam:<16} n/a (RMS error outside the computed optimal frontier)", highlight=False)
        for o in res.optima:
            for line in optimum_lines(o):
                console.print(line, highlight=False)
    console.print(f"wrote {', '.join(str(f) for f in study.files)}", highlight=False, soft_wrap=True)
