"""``sosmc scenarios``, ``sosmc run`` and ``sosmc reproduce``: one scenario, and the paper's five."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..errors import SosmcError
from ..io.toml import check_seconds
from ..sim.feedforward import NUMERICS
from ..studies.reproduce import REPRODUCE_NUMERICS, reproduce as run_all
from ..studies.run import execute, plan, simulate
from ._options import defaults, out_path
from .app import app, check_output_file, check_output_folder, console, err_console, metrics_table, user_errors


@app.command()
@user_errors
def scenarios() -> None:
    """List the built-in scenarios with a one-line description."""
    from ..io.scenarios import builtin_names, load_scenario

    for name in builtin_names():
        console.print(f"[bold]{name:<18}[/bold] {load_scenario(name).description}", highlight=False)


@app.command()
@user_errors
def run(
    scenario: str = typer.Argument(..., help="a built-in scenario name (see 'sosmc scenarios') or a scenario .toml file"),
    controller: str = typer.Option(defaults(simulate)["controller"], "--controller", "-c", help="smc | sosmc | pid | nmpc"),
    costate: Optional[str] = typer.Option(None, help="SOSMC costate: windowed | receding | none (default: the scenario's)"),
    uncertainty: Optional[str] = typer.Option(None, help="plant uncertainty: none | reference | table2 | random"),
    seed: Optional[int] = typer.Option(None, help="seed of the 'random' uncertainty"),
    dt: Optional[float] = typer.Option(None, help="RK4 step (s)"),
    t_final: Optional[float] = typer.Option(None, "--t-final", help="simulated time (s)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", parser=out_path, metavar="<path>",
        help="write the time series to this netCDF file"),
    record_every: int = typer.Option(1, "--record-every", min=1,
                                     help="with --out, record every N-th step (N divides the step count; "
                                          "a long run's records then fit in memory)"),
    numerics: Optional[str] = typer.Option(None, "--numerics", help="exact (RK4, exact feed-forward) | authors "
                                           "(the authors' Simulink numerics: ode5 at 0.1 s unless --dt, Derivative "
                                           "blocks); default: the scenario's, exact"),
    actuation: Optional[str] = typer.Option(None, "--actuation", help="ideal (B f, the paper's) | thrusters (the "
                                            "vehicle's [[thrusters]]: allocation, saturation, lag); default: the "
                                            "scenario's"),
) -> None:
    """Simulate one scenario, print its metrics and optionally write the time series (netCDF).

    The scenario's [current] and [sensors] tables, if any, apply (docs/realism.md)."""
    from ..io.scenarios import load_scenario

    check_seconds(dt, "--dt")
    check_seconds(t_final, "--t-final")
    if seed is not None and not 0 <= seed < 2**63:
        raise SosmcError(f"--seed must be a whole number 0 <= seed < 2**63 (jax.random's int64 key; got {seed})")
    if numerics is not None and numerics not in NUMERICS:
        raise SosmcError(f"unknown --numerics '{numerics}'; choose one of {', '.join(NUMERICS)}")
    scn = load_scenario(scenario)
    if out is not None:
        if out.suffix not in (".nc", ".nc4", ".netcdf"):
            raise SosmcError(f"--out '{out}' should end in .nc (netCDF)")
        if out.is_dir():
            raise SosmcError(f"--out '{out}' is a folder; give a file name such as '{out / 'run.nc'}'")
        check_output_file(out)
    elif record_every != 1:
        raise SosmcError("--record-every applies to a recorded run; add --out FILE.nc")
    p = plan(scn, controller, costate=costate, uncertainty=uncertainty, seed=seed, dt=dt, t_final=t_final,
             record=out is not None, record_every=record_every, numerics=numerics, actuation=actuation,
             names={"t_final": "--t-final", "dt": "--dt"})
    timing = None
    with console.status(f"simulating {scn.name} with {controller.upper()} (compiling on first use)"):
        if controller == "nmpc":  # the per-solve time, the run timed apart from its compilation
            from ..studies.nmpc import timed_execute

            r, timing = timed_execute(p)
        else:
            r = execute(p)
    label = controller.upper() + (f" ({r.costate})" if r.costate else "")
    console.print(metrics_table(f"{scn.name}: {label}, uncertainty '{r.uncertainty}', {r.scenario.numerics} "
                                f"numerics, dt = {r.dt:g} s, "
                                f"t_final = {r.t_final:g} s", {label: r.metrics}))
    eta = r.final_eta
    console.print(f"final pose: x = {eta[0]:.3f} m, y = {eta[1]:.3f} m, z = {eta[2]:.3f} m, "
                  f"theta = {float(eta[4]) * 57.29577951308232:.2f} deg, psi = {float(eta[5]) * 57.29577951308232:.2f} deg",
                  highlight=False)
    if timing is not None:
        console.print(timing.line(), highlight=False)
    if out is not None:
        r.to_netcdf(out)
        console.print(f"wrote {out}")


@app.command()
@user_errors
def reproduce(
    out: Path = typer.Option(Path("results"), "--out", "-o", parser=out_path, metavar="<path>", help="output folder"),
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the figures"),
    numerics: str = typer.Option(defaults(run_all)["numerics"], "--numerics",
                                 help="both (the exact loop and the authors' numerics, side by side) | exact "
                                      "(the exact loop only, faster)"),
) -> None:
    """Run the paper's five scenarios with SMC and SOSMC; write summary.json, figures and the report."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    check_output_folder(out)
    if numerics not in REPRODUCE_NUMERICS:
        raise SosmcError(f"unknown --numerics '{numerics}'; choose one of {', '.join(REPRODUCE_NUMERICS)}")
    with Progress(TextColumn("{task.description:<40}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=err_console) as bar:
        task = bar.add_task("simulating (compiling on first use)", total=None)

        def progress(done, total, label):
            bar.update(task, completed=done, total=total, description=label)

        summary = run_all(out, progress=progress, figures=not no_figures, numerics=numerics)
    authors = summary.get("authors_numerics", {})
    table = Table(title="effort improvement (Eq. 27): paper vs this run")
    columns = ["scenario", "paper (%)", "exact (%)"] + (["authors' numerics (%)"] if authors else [])
    for c in columns + ["SMC path avg (mm)", "SOSMC path avg (mm)"]:
        table.add_column(c, justify="right" if c != "scenario" else "left", no_wrap=c == "scenario")
    for name, s in summary["scenarios"].items():
        extra = [f"{authors[name]['effort_improvement_pct']:.2f}"] if authors else []
        table.add_row(name, f"{s['paper'].get('effort_improvement_pct', float('nan')):.2f}",
                      f"{s['effort_improvement_pct']:.2f}", *extra, f"{s['smc']['path_error_avg_mm']:.2f}",
                      f"{s['sosmc']['path_error_avg_mm']:.2f}")
    console.print(table)
    console.print(f"wrote {out / 'summary.json'}, {out / 'report.md'}, {out / 'report.html'}"
                  + ("" if no_figures else f" and {out / 'figures'}/"))
