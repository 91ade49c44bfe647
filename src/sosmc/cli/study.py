"""CLI commands of the optimality study: ``sosmc optimal``, ``sosmc frontier``, ``sosmc tune``.

Registered on the main app by :func:`register` (one line in :mod:`sosmc.cli`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..control.smc import COSTATE_MODES
from ..errors import SosmcError


def _parse_floats(text: str, name: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SosmcError(f"{name} must be a comma-separated list of numbers (got '{text}')") from None
    if not vals or any(not np.isfinite(v) or v < 0 for v in vals):
        raise SosmcError(f"{name} must hold non-negative numbers (got '{text}')")
    return vals


def convergence_line(rep) -> str:
    """How far the solver got: |dJ/df| and |dJ/dv| by the exact discrete adjoint, iterations, wall time."""
    common = (f"  |dJ/df| = {rep.grad_norm:.3g} (at the SMC history {rep.grad_norm0:.3g}); |dJ/dv| (SMC-stabilised "
              f"coordinates) = {rep.grad_norm_v:.3g} (at the SMC history {rep.grad_norm_v0:.3g}); ")
    if rep.method == "ddp":
        return (common + f"Newton decrement {rep.decrement:.3g}; {rep.iterations} DDP iterations, "
                f"{rep.evaluations} forward passes, {rep.wall_s:.1f} s (+ {rep.compile_s:.0f} s compiling); "
                f"converged: {rep.converged} ({rep.message})")
    return (common + f"{rep.iterations} L-BFGS iterations, {rep.evaluations} evaluations, {rep.wall_s:.1f} s; "
            f"converged: {rep.converged} ({rep.message})")


def optimum_lines(res) -> list[str]:
    rep = res.report
    nm, cl = res.nominal_metrics, res.closed_loop_metrics or {}
    lines = [
        f"optimum of '{res.scenario}' (Q x {res.q_scale:g}, U x {res.u_scale:g}; RK4 dt = {res.dt:g} s, "
        f"f held on a {res.control_dt:g} s grid, nominal model)",
        f"  J*  = {rep.J:.6g}   J(SMC history) = {rep.J0:.6g}   ratio {rep.J / rep.J0:.4f}"
        f"   (SMC closed loop at dt: {res.J_smc_closed_loop:.6g})",
        convergence_line(rep),
        f"  nominal (open loop): effort {nm['effort']:.6g} N^2 s, RMS path error {nm['path_error_rms_mm']:.2f} mm, "
        f"avg {nm['path_error_avg_mm']:.2f} mm, max {nm['path_error_max_mm']:.1f} mm, "
        f"yaw avg {nm['yaw_error_avg_deg']:.3f} deg",
    ]
    if cl:
        lines.append(f"  on the scenario's plant (SMC tracking x*): effort {cl['effort']:.6g} N^2 s, "
                     f"RMS path error {cl['path_error_rms_mm']:.2f} mm, avg {cl['path_error_avg_mm']:.2f} mm, "
                     f"max {cl['path_error_max_mm']:.1f} mm, yaw avg {cl['yaw_error_avg_deg']:.3f} deg")
    return lines


def _tune_lines(tr) -> list[str]:
    names = list(tr.scenario.vehicle.inputs)
    fmt = lambda d: ", ".join(f"{n}={v:.4g}" for n, v in zip(names, d))  # noqa: E731
    out = [f"  paper delta: {fmt(tr.delta_paper)}", f"  tuned delta: {fmt(tr.delta)}"]
    for label, m in (("SMC", tr.smc), ("SOSMC paper delta", tr.paper), ("SOSMC tuned delta", tr.tuned)):
        out.append(f"  {label:<18} effort {m['effort']:.6g} N^2 s, path avg {m['path_error_avg_mm']:.2f} mm, "
                   f"max {m['path_error_max_mm']:.1f} mm, yaw avg {m['yaw_error_avg_deg']:.3f} deg")
    if tr.robust:
        r = tr.robust
        out.append(f"  worst of the robust plants (tuned): path avg {r['path_error_avg_mm']:.2f} mm, "
                   f"max {r['path_error_max_mm']:.1f} mm, yaw avg {r['yaw_error_avg_deg']:.3f} deg")
    out.append(f"  {tr.evaluations} closed-loop runs at dt = {tr.dt_search:g} s in {tr.generations} generations, "
               f"{tr.wall_s:.0f} s")
    return out


def register(app: typer.Typer) -> None:
    from .app import console, err_console, user_errors

    def progress_bar():
        from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        return Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err_console,
                        transient=True)

    @app.command()
    @user_errors
    def optimal(
        scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file"),
        q: float = typer.Option(1.0, "--q", help="scale on the scenario's Q (state weight of Eq. 20)"),
        u: float = typer.Option(1.0, "--u", help="scale on the scenario's U (input weight of Eq. 20)"),
        dt: float = typer.Option(0.1, "--dt", help="RK4 step of the optimisation (s)"),
        control_dt: Optional[float] = typer.Option(None, "--control-dt", help="force grid (s; default = dt)"),
        method: str = typer.Option("ddp", "--method",
                                   help="ddp (second-order DDP, the default) | lbfgs (L-BFGS, slow on long horizons)"),
        maxiter: Optional[int] = typer.Option(None, "--maxiter",
                                              help="iteration cap (default 200 for ddp, 1000 for lbfgs)"),
        polish: Optional[int] = typer.Option(None, "--polish",
                                             help="lbfgs only: iterations in the plain f coordinates (default 300)"),
        t_final: Optional[float] = typer.Option(None, "--t-final", help="horizon (s; default the scenario's)"),
        out: Optional[Path] = typer.Option(None, "--out", "-o", help="write the optimum (netCDF file, or a folder)"),
    ) -> None:
        """The open-loop optimum of Eq. 20 on the nominal model (SPEC §7), from the SMC history (DDP by default)."""
        from ..io.results import optimal_dataset
        from ..io.files import atomic_write
        from ..io.scenarios import load_scenario
        from ..studies.optimal import METHODS, optimal as solve

        if method not in METHODS:
            raise SosmcError(f"unknown --method '{method}'; choose from {', '.join(METHODS)}")
        if method == "ddp" and polish is not None:
            raise SosmcError("--polish applies to --method lbfgs only (DDP needs no polish)")
        if maxiter is None:
            maxiter = 200 if method == "ddp" else 1000
        polish = (300 if method == "lbfgs" else 0) if polish is None else polish
        if maxiter < 1 or polish < 0:
            raise SosmcError("--maxiter must be >= 1 and --polish >= 0")
        scn = load_scenario(scenario)
        if t_final is not None:
            if not t_final > 0:
                raise SosmcError(f"--t-final must be > 0 (got {t_final:g})")
            scn = scn.replace(t_final=float(t_final))
        path = None
        if out is not None:
            path = out / f"optimal_{scn.name}.nc" if (out.is_dir() or out.suffix == "") else out
            if path.suffix not in (".nc", ".nc4"):
                raise SosmcError(f"--out '{out}' should be a folder or end in .nc (netCDF)")
        with console.status(f"optimising {scn.name} (compiling, then {method.upper()})") as status:
            res = solve(scn, q_scale=q, u_scale=u, dt=dt, control_dt=control_dt or dt, method=method,
                        maxiter=maxiter, polish_iter=polish, progress=status.update)
        for line in optimum_lines(res):
            console.print(line, highlight=False)
        if path is not None:
            ds = optimal_dataset(res, scn)
            atomic_write(path, lambda p: ds.to_netcdf(p))
            console.print(f"wrote {path}")

    @app.command()
    @user_errors
    def frontier(
        scenarios: list[str] = typer.Argument(..., help="scenario names or .toml files"),
        out: Path = typer.Option(Path("frontier"), "--out", "-o", help="output folder"),
        dt: float = typer.Option(0.05, "--dt", help="RK4 step of the SMC/SOSMC sweeps (s)"),
        delta_scales: str = typer.Option(",".join(map(str, (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0))), "--delta-scales"),
        lambda_scales: str = typer.Option("0.5,1,2,4", "--lambda-scales"),
        q_scales: str = typer.Option("1,100,1000,10000,100000,1000000", "--q-scales", help="Q/U ratios (scale on Q) of the optimum"),
        costates: str = typer.Option("windowed,receding,none", "--costates"),
        opt_dt: float = typer.Option(0.1, "--opt-dt", help="RK4 step and force grid of the optimum (s)"),
        opt_method: str = typer.Option("ddp", "--opt-method", help="solver of the optimum: ddp | lbfgs"),
        opt_maxiter: Optional[int] = typer.Option(None, "--opt-maxiter",
                                                  help="iteration cap per Q scale (default 200 ddp, 300 lbfgs)"),
        tune_delta: bool = typer.Option(True, "--tune/--no-tune",
                                        help="also tune delta for the paper-delta SOSMC's average path error"),
        report: bool = typer.Option(True, "--report/--no-report", help="write DIR/report.md"),
    ) -> None:
        """Effort-accuracy frontiers (SMC, SOSMC per costate mode, optimum) with the efficiency gap; Parquet + PNG."""
        from ..studies.frontier import figure, frontier as run_frontier, write_table
        from ..io.files import atomic_write_text
        from ..io.scenarios import load_scenario

        from ..studies.optimal import METHODS

        if out.exists() and not out.is_dir():
            raise SosmcError(f"--out '{out}' exists and is not a folder")
        if opt_method not in METHODS:
            raise SosmcError(f"unknown --opt-method '{opt_method}'; choose from {', '.join(METHODS)}")
        if opt_maxiter is None:
            opt_maxiter = 200 if opt_method == "ddp" else 300
        if opt_maxiter < 1:
            raise SosmcError("--opt-maxiter must be >= 1")
        ds = _parse_floats(delta_scales, "--delta-scales")
        ls = _parse_floats(lambda_scales, "--lambda-scales")
        qs = _parse_floats(q_scales, "--q-scales")
        if any(v <= 0 for v in ls + qs):
            raise SosmcError("--lambda-scales and --q-scales must be > 0")
        cs = tuple(c.strip() for c in costates.split(",") if c.strip())
        for c in cs:
            if c not in COSTATE_MODES:
                raise SosmcError(f"unknown costate mode '{c}'; choose from {', '.join(COSTATE_MODES)}")
        scns = [load_scenario(s) for s in scenarios]
        results, tunes = [], {}
        with progress_bar() as bar:
            task = bar.add_task("starting")
            say = lambda msg: bar.update(task, description=msg)  # noqa: E731
            for scn in scns:
                res = run_frontier(scn, dt=dt, delta_scales=ds, lambda_scales=ls, costates=cs, q_scales=qs,
                                   opt_dt=opt_dt, opt_method=opt_method, opt_maxiter=opt_maxiter, progress=say)
                results.append(res)
                figure(res, out / f"frontier_{scn.name}.png")
                if tune_delta:
                    from ..studies.run import simulate
                    from ..studies.tune import tune

                    say(f"{scn.name}: tuning delta")
                    target = simulate(scn, "sosmc", record=False).metrics["path_error_avg_mm"]
                    try:
                        tr = tune(scn, path_error_mm=target, dt=dt, progress=lambda m, s=scn: say(f"{s.name}: tune: {m}"))
                        tr.scenario.write(out / f"{scn.name}_tuned.toml")
                        tunes[scn.name] = (target, tr, None)
                    except SosmcError as exc:
                        tunes[scn.name] = (target, None, str(exc))
            write_table(results, out / "frontier.parquet")
        summary = {}
        for res in results:
            console.print(f"[bold]{res.scenario}[/bold]: efficiency gap (SOSMC effort / optimal effort at equal "
                          "RMS path error, paper's delta):", highlight=False)
            for fam, g in res.gaps.items():
                console.print(f"  {fam:<16} {g:.3f}" if np.isfinite(g) else
                              f"  {fam:<16} n/a (RMS error outside the computed optimal frontier)", highlight=False)
            for o in res.optima:
                for line in optimum_lines(o):
                    console.print(line, highlight=False)
            summary[res.scenario] = dict(gaps=res.gaps)
        if report:
            text = report_markdown(results, tunes, out)
            atomic_write_text(out / "report.md", text)
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float))
        console.print(f"wrote {out / 'frontier.parquet'}, {out}/frontier_*.png"
                      + (f", {out / 'report.md'}" if report else ""))

    @app.command()
    @user_errors
    def tune(
        scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file"),
        path_error_mm: float = typer.Option(..., "--path-error-mm", help="bound on the time-average path error (mm)"),
        peak_path_error_mm: Optional[float] = typer.Option(None, "--peak-path-error-mm", help="bound on the peak (mm)"),
        yaw_error_deg: Optional[float] = typer.Option(None, "--yaw-error-deg", help="bound on the average yaw error"),
        robust: int = typer.Option(0, "--robust", help="also meet the bounds on N random plants (SPEC §3)"),
        costate: Optional[str] = typer.Option(None, "--costate", help="windowed | receding | none"),
        dt: float = typer.Option(0.05, "--dt", help="RK4 step of the search (the result is re-checked at the scenario's)"),
        out: Path = typer.Option(..., "--out", "-o", help="the tuned scenario (.toml)"),
    ) -> None:
        """Per-input delta of least effort meeting the error bounds (batched pattern search, fresh re-check)."""
        from ..io.scenarios import load_scenario
        from ..studies.tune import tune as run_tune

        if out.suffix != ".toml":
            raise SosmcError(f"--out '{out}' should end in .toml")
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
        for line in _tune_lines(tr):
            console.print(line, highlight=False)
        console.print(f"wrote {out} (run it with: sosmc run {out})")


def report_markdown(results, tunes, out: Path) -> str:
    """DIR/report.md: frontier figures, efficiency gaps, the optima's convergence, tuned vs paper delta."""
    lines = ["# How good is SOSMC? Optimal reference, frontiers and delta tuning", "",
             "Effort is ∫ f'f dt (N² s, Eq. 27's integrand); all SMC/SOSMC/optimum-on-plant points run on the "
             "scenario's uncertain plant. SMC/SOSMC sweeps at the step given in the table (`dt`), the optimum at "
             "its own `dt` (RK4 step = force grid). RMS path error is computed from the recorded states.", "",
             "The *efficiency gap* is SOSMC's effort divided by the optimal effort at the same RMS path error, "
             "interpolated log-log on the optimum-on-plant frontier (n/a outside its range). Each optimum is solved "
             "by DDP (unless stated) and its convergence is listed below (|dJ/df| by the exact discrete adjoint, "
             "Newton decrement); an optimum with `converged: False` over-estimates the least effort, and a gap "
             "against it is only a lower bound. A converged optimum is still a local one (nonconvex problem).", ""]
    for res in results:
        tab = res.table
        lines += [f"## {res.scenario}", "", f"![frontier](frontier_{res.scenario}.png)", "",
                  "| family | efficiency gap at the paper's δ |", "|---|---|"]
        for fam, g in res.gaps.items():
            lines.append(f"| {fam} | {g:.3f} |" if np.isfinite(g) else f"| {fam} | n/a (outside frontier) |")
        lines += ["", "| family | scale | effort (N² s) | RMS path (mm) | avg path (mm) | max path (mm) | "
                  "avg yaw (deg) | gap |", "|---|---|---|---|---|---|---|---|"]
        for r in tab.itertuples():
            gap = getattr(r, "efficiency_gap", np.nan)
            lines.append(f"| {r.family} | {r.scale:g} | {r.effort:.6g} | {r.path_error_rms_mm:.2f} | "
                         f"{r.path_error_avg_mm:.2f} | {r.path_error_max_mm:.1f} | {r.yaw_error_avg_deg:.3f} | "
                         + (f"{gap:.3f} |" if np.isfinite(gap) else "– |"))
        lines += ["", "Optima (SPEC §7):", "", "```"]
        for o in res.optima:
            lines += optimum_lines(o)
        lines += ["```", ""]
        if res.scenario in tunes:
            target, tr, err = tunes[res.scenario]
            lines += [f"δ tuned for the paper-δ SOSMC's average path error ({target:.2f} mm, fresh run at the "
                      "scenario's step):", "", "```"]
            lines += _tune_lines(tr) if tr is not None else [f"  {err}"]
            lines += ["```", ""]
    return "\n".join(lines) + "\n"
