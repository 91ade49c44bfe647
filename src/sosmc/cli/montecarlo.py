"""``sosmc montecarlo``: the Monte Carlo robustness study (:mod:`sosmc.studies.montecarlo`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional, Tuple

import typer

from ..errors import ConfigError
from ..io.files import check_links
from ..studies.montecarlo import ACCELERATOR_CHUNK_SIZE, DEFAULT_CHUNK_SIZE, WARN_HOURS, make_spec, run_study
from ._options import defaults, out_path
from .app import PROCESS, app, console, err_console, user_errors

_D, _R = defaults(make_spec), defaults(run_study)


@app.command()
@user_errors
def montecarlo(
    scenario: str = typer.Argument(..., help="a built-in scenario name or a scenario .toml file"),
    runs: int = typer.Option(..., "--runs", "-n", help="number of random plants"),
    seed: int = typer.Option(_D["seed"], help="seed, 0 <= seed < 2**63: run i uses fold_in(PRNGKey(seed), i)"),
    controller: str = typer.Option(_D["controller"], "--controller", "-c", help="smc | sosmc | both"),
    costate: Optional[str] = typer.Option(None, help="SOSMC costate: windowed | receding | none"),
    uncertainty: str = typer.Option(_D["uncertainty"], help="random | table2 (only the Table 2 deviations drawn)"),
    scale: Optional[Tuple[float, float]] = typer.Option(None, help="bounds LO HI of the factor on each "
                                                        "'reference' coefficient (default: presets)"),
    table2_scale: Optional[float] = typer.Option(None, "--table2-scale", help="bound of the signed factor "
                                                 "on each Table 2 deviation"),
    t_final: Optional[float] = typer.Option(None, "--t-final", help="simulated time (s)"),
    dt: Optional[float] = typer.Option(None, help="RK4 step (s)"),
    out: Path = typer.Option(Path("montecarlo"), "--out", "-o", parser=out_path, metavar="<path>",
        help="output folder"),
    scheduler: Optional[str] = typer.Option(None, help="address of a running dask.distributed scheduler "
                                            "(needs pip install 'sosmc[dask]')"),
    workers: int = typer.Option(_R["workers"], "--workers", "-j", help="worker processes on this machine (one core "
                                "each, loopback only; ignored with --scheduler; > 1 needs pip install "
                                "'sosmc[dask]'); without, a compiled loop uses every core"),
    resume: bool = typer.Option(False, "--resume", help="continue the study already in --out"),
    chunk_size: Optional[int] = typer.Option(None, "--chunk-size", help=f"runs per chunk (default {DEFAULT_CHUNK_SIZE},"
                                             f" {ACCELERATOR_CHUNK_SIZE} on a GPU; with --resume, the study's own)"),
    no_figures: bool = typer.Option(False, "--no-figures", help="skip the figures"),
    max_hours: float = typer.Option(_R["max_hours"], "--max-hours", help="refuse a study estimated (from its "
                                    "first chunk) to take longer than this many hours; one over "
                                    f"{WARN_HOURS:g} h gets a warning"),
    numerics: Optional[str] = typer.Option(None, "--numerics", help="exact | authors (ode5 at 0.1 s unless --dt, "
                                           "Derivative-block feed-forward); default: the scenario's, exact"),
) -> None:
    """Monte Carlo robustness: N random plants, SMC and SOSMC on the same draws; runs.parquet, summary.json, figures."""
    check_links(out)  # before --resume reads the folder
    if scheduler is not None and not scheduler.strip():
        raise ConfigError("--scheduler is empty; give the scheduler's address (e.g. tcp://host:8786) or leave it "
                          "out to run here")
    spec = make_spec(scenario, runs, seed=seed, controller=controller, costate=costate, uncertainty=uncertainty,
                     scale=scale, table2_scale=table2_scale, chunk_size=chunk_size, t_final=t_final, dt=dt,
                     numerics=numerics, resume_from=out if resume else None)
    t0 = time.perf_counter()
    PROCESS["on_interrupt"] = "the chunks finished are kept: the same command with --resume continues the study"
    summary = _run(spec, out, t0, resume, scheduler, workers, no_figures, max_hours)
    st = summary["statistics"]
    if "effort_improvement_pct" in st and st["effort_improvement_pct"]["n"]:
        d = st["effort_improvement_pct"]
        lo, hi = d["ci95"]
        ci = "n/a (one run)" if lo is None else f"[{lo:.2f}, {hi:.2f}] %"
        console.print(f"effort improvement: mean {d['mean']:.2f} %, 95 % CI {ci}, 5-95 % [{d['p5']:.2f}, "
                      f"{d['p95']:.2f}] % over {d['n']} run{'s' if d['n'] > 1 else ''}", highlight=False)
    console.print(f"diverged: {summary['fraction_diverged']['any'] * 100:.2f} % of {summary['runs']} runs",
                  highlight=False)
    console.print(f"wrote {out / 'runs.parquet'}, {out / 'summary.json'}"
                  + ("" if no_figures else f" and {out / 'figures'}/"))


def _run(spec, out, t0, resume, scheduler, workers, no_figures, max_hours) -> dict:
    """The study under a progress bar (on a terminal); its summary."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=err_console, transient=True, disable=not err_console.is_terminal) as bar:
        task = bar.add_task(f"{spec.scenario} (first chunk compiles)", total=spec.runs, rate="")
        first = {}

        def progress(done, total):
            if "done" not in first:
                first["done"] = done
                bar.update(task, completed=done)
                return
            new = done - first["done"]
            el = time.perf_counter() - t0
            bar.update(task, completed=done, description=spec.scenario, rate=f"{new / el:.1f} runs/s")

        summary = run_study(spec, out, resume=resume, scheduler=scheduler, workers=workers, progress=progress,
                            figures=not no_figures, max_hours=max_hours,
                            note=lambda m: err_console.print(m, markup=False, highlight=False, soft_wrap=True))
    return summary
