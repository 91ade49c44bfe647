"""``sosmc optimal``: the open-loop optimum of Eq. 20 (:mod:`sosmc.studies.optimal`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer

from ..errors import SosmcError
from ..io.summaries import optimum_lines
from ..io.toml import check_seconds
from ..sim.loop import check_multiple, check_steps
from ..studies.optimal import METHODS, SOLVER_DEFAULTS, optimal as solve
from ._options import defaults, out_path
from .app import app, check_output_file, check_output_folder, console, user_errors

_D = defaults(solve)
_DDP, _LBFGS = SOLVER_DEFAULTS["ddp"], SOLVER_DEFAULTS["lbfgs"]


@app.command(short_help="The open-loop force history of least cost J on the nominal model (DDP by default).")
@user_errors
def optimal(
    scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file"),
    q: float = typer.Option(_D["q_scale"], "--q", help="scale on the scenario's Q (state weight of Eq. 20)"),
    u: float = typer.Option(_D["u_scale"], "--u", help="scale on the scenario's U (input weight of Eq. 20)"),
    dt: float = typer.Option(_D["dt"], "--dt", help="RK4 step of the optimisation (s)"),
    control_dt: Optional[float] = typer.Option(None, "--control-dt", help="force grid (s; default = dt)"),
    method: str = typer.Option(_D["method"], "--method",
                               help="ddp (second-order DDP, the default) | lbfgs (L-BFGS, slow on long horizons)"),
    maxiter: Optional[int] = typer.Option(
        None, "--maxiter", help=f"iteration cap (default {_DDP.maxiter} for ddp, {_LBFGS.maxiter} for lbfgs)"),
    polish: Optional[int] = typer.Option(
        None, "--polish", help=f"lbfgs only: iterations in the plain f coordinates (default {_LBFGS.polish_iter})"),
    t_final: Optional[float] = typer.Option(None, "--t-final", help="horizon (s; default the scenario's)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", parser=out_path, metavar="<path>",
        help="write the optimum (netCDF file, or a folder)"),
) -> None:
    """The open-loop force history of least cost J (paper Eq. 20) on the nominal model, from the SMC history (DDP by default)."""
    from ..io.results import optimal_dataset, write_netcdf
    from ..io.scenarios import load_scenario

    if method not in METHODS:
        raise SosmcError(f"unknown --method '{method}'; choose from {', '.join(METHODS)}")
    if method == "ddp" and polish is not None:
        raise SosmcError("--polish applies to --method lbfgs only (DDP needs no polish)")
    if (maxiter is not None and maxiter < 1) or (polish is not None and polish < 0):
        raise SosmcError("--maxiter must be >= 1 and --polish >= 0")
    check_seconds(control_dt, "--control-dt")  # 0 used to mean the default
    scn = load_scenario(scenario)
    if check_seconds(t_final, "--t-final") is not None:
        # the optimum steps at --dt on the --control-dt grid, whatever the scenario's own dt and control_dt
        grid = ("--control-dt", control_dt) if control_dt is not None else ("--dt", dt)
        check_multiple(t_final, grid[1], "--t-final", step_name=grid[0])
        check_steps(t_final, dt, "--t-final", "--dt")
        scn = dataclasses.replace(scn, t_final=float(t_final))
    path = None
    if out is not None:
        path = out / f"optimal_{scn.name}.nc" if (out.is_dir() or out.suffix == "") else out
        if path.suffix not in (".nc", ".nc4"):
            raise SosmcError(f"--out '{out}' should be a folder or end in .nc (netCDF)")
        if path is not out:
            check_output_folder(out)
        else:
            check_output_file(path)
    with console.status(f"optimising {scn.name} (compiling, then {method.upper()})") as status:
        res = solve(scn, q_scale=q, u_scale=u, dt=dt, control_dt=dt if control_dt is None else control_dt,
                    method=method, maxiter=maxiter, polish_iter=polish, progress=status.update)
    for line in optimum_lines(res):
        console.print(line, highlight=False)
    if path is not None:
        write_netcdf(optimal_dataset(res, scn), path)
        console.print(f"wrote {path}")

