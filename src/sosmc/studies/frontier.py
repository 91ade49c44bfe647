"""Energy-accuracy frontiers: effort (Eq. 27's integral of f'f) against tracking error.

Families, all evaluated on the scenario's (uncertain) plant:

- ``smc``: the SMC of Eq. 16-19 with its switching gains lambda scaled (scale 1 = the paper's point);
- ``sosmc_<costate>``: the SOSMC of Eq. 26 with the paper's delta scaled, for each costate mode
  (docs/control.md; scale 0 is SMC exactly);
- ``pid`` (with ``controllers`` naming it): the PID of docs/control.md with its bandwidth omega scaled
  (scale 1 = the default rule's operating point), the pole-placement gains recomputed at each omega;
- ``nmpc`` (:func:`nmpc_sweep`): the NMPC with its state weight Q scaled against U (its point for the gap:
  the scale whose RMS path error is nearest the paper's SOSMC);
- ``smc_nominal``, ``sosmc_windowed_nominal`` (``pid_nominal``, ``nmpc_nominal``): the same sweeps on the
  nominal plant;
- ``optimal``: the optimum (docs/studies.md) for Q scaled against U (:mod:`sosmc.studies.optimal`), tracked on the
  plant by SMC on the residual; ``optimal_nominal`` is the same history on the nominal model
  (open loop, the model it was optimised on).

The SMC, SOSMC and PID sweeps are one ``vmap`` over the Controller pytree each. RMS path error is
computed here from the recorded states (trapezoidal rule), not in the simulation loop.

The *efficiency gap* of a controller's point (SMC, SOSMC, PID) is its effort divided by the optimal effort at the same RMS
path error, interpolated (log-log) along the ``optimal`` frontier (on the scenario's plant; for the
``*_nominal`` families along ``optimal_nominal``, the like-for-like comparison on the model the optimum
knows); outside the frontier's range of errors it is not extrapolated (NaN). The optima are solved by
DDP to a Newton decrement at the rounding level of J (each row carries ``converged``, |dJ/df| and the
decrement). Each is a local optimum of a nonconvex problem, reached by homotopy from the SMC history,
so its effort is an upper bound on the true least effort and a gap against it a lower bound on the
true gap; converged, that bound is no longer loosened by a solver stopped early.

:func:`frontier_study` (``sosmc frontier``) runs several scenarios, tunes delta on each
(:mod:`sosmc.studies.tune`) and writes the figures, the table, ``report.md`` and ``summary.json``
through :mod:`sosmc.io.frontier`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..control.smc import COSTATE_MODES
from ..errors import ConfigError, SosmcError
from ..io.files import atomic_write_text, json_text
from ..io.frontier import figure, report_markdown, write_table
from ..io.scenarios import Scenario, load_scenario
from ..sim.batch import simulate_batch, stack
from ..sim.loop import check_multiple
from ..sim.metrics import path_statistics
from .optimal import DEFAULT_DT as DEFAULT_OPT_DT, METHODS
from .tune import TuneResult

# the defaults of the sweeps (the CLI shows them as written here: "0.5,1,2,4", hence the ints)
DEFAULT_DT = 0.05
DEFAULT_DELTA_SCALES = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0)
DEFAULT_LAMBDA_SCALES = (0.5, 1, 2, 4)
DEFAULT_Q_SCALES = (1, 100, 1_000, 10_000, 100_000, 1_000_000)
DEFAULT_COSTATES = ("windowed", "receding", "none")
DEFAULT_BANDWIDTH_SCALES = (0.5, 1, 2, 4)
DEFAULT_NMPC_SCALES = (1_000, 10_000, 100_000, 1_000_000)  # on the scenario's Q: at Q x 1 the NMPC barely tracks
DEFAULT_CONTROLLERS = ("smc", "sosmc")
FRONTIER_CONTROLLERS = ("smc", "sosmc", "pid", "nmpc")
COLUMNS = ("scenario", "family", "scale", "plant", "effort", "path_error_rms_mm", "path_error_avg_mm",
           "path_error_max_mm", "yaw_error_avg_deg", "yaw_error_max_deg", "mechanical_work_J", "failed", "dt")


def errors_from_records(veh, x, eta_d, dt: float) -> dict:
    """Path / yaw error statistics from recorded states x (T, 2n) and references eta_d (T, n), uniform samples."""
    stats = path_statistics(veh, x, eta_d)
    return {k: stats[k] for k in ("path_error_rms_mm", "path_error_avg_mm", "path_error_max_mm",
                                  "yaw_error_avg_deg", "yaw_error_max_deg")}


def sweep(scn: Scenario, controllers, *, dt: float, unc=None, control_every: int = 1) -> list[dict]:
    """Run a list of prepared Controllers (same kind and costate) as one vmapped closed loop; metrics per run."""
    check_multiple(scn.t_final, dt, "t_final", step_name="--dt")
    veh = scn.vehicle
    unc = scn.plant_uncertainty() if unc is None else unc
    out = simulate_batch(veh, unc, scn.reference, stack(controllers), scn.initial_state(), dt=dt,
                         n_steps=int(round(scn.t_final / dt)), batched=("ctrl",), mode="trajectory",
                         control_every=control_every)
    rows = []
    for i in range(len(controllers)):
        failed = bool(out.failed[i])
        if failed:
            row = {k: float("nan") for k in COLUMNS[4:11]}
        else:
            row = errors_from_records(veh, out.records["x"][i], out.records["eta_d"][i], dt)
            row["effort"] = float(out.metrics["effort"][i])
            row["mechanical_work_J"] = float(out.metrics["mechanical_work_J"][i])
        row["failed"] = failed
        rows.append(row)
    return rows


def delta_sweep(scn: Scenario, scales, costate: str, dt: float, unc=None) -> list[dict]:
    base = scn.controller("sosmc", costate)
    ctrls = [base.replace(delta=base.delta * float(s)) for s in scales]
    return sweep(scn, ctrls, dt=dt, unc=unc)


def lambda_sweep(scn: Scenario, scales, dt: float, unc=None) -> list[dict]:
    base = scn.controller("smc")
    return sweep(scn, [base.replace(lam=base.lam * float(s)) for s in scales], dt=dt, unc=unc)


def pid_sweep(scn: Scenario, scales, dt: float, unc=None) -> list[dict]:
    """PID with its bandwidth scaled (:meth:`Scenario.pid_controller`), one vmap over the PID pytree."""
    try:
        ctrls = [scn.pid_controller(bandwidth_scale=float(s)) for s in scales]
    except ConfigError as exc:
        raise ConfigError(f"--bandwidth-scales: {exc}") from None
    return sweep(scn, ctrls, dt=dt, unc=unc)


def nmpc_sweep(scn: Scenario, scales, dt: float, unc=None) -> list[dict]:
    """The NMPC hook: its state weight Q scaled against U (scale 1 = the scenario's), one vmap."""
    base = scn.controller("nmpc")
    interval = base.shift * base.dt  # the NMPC's control interval: the loop holds its force over it
    check_multiple(interval, dt, "the NMPC's control interval", step_name="--dt")
    return sweep(scn, [base.replace(Q=base.Q * float(s)) for s in scales], dt=dt, unc=unc,
                 control_every=int(round(interval / dt)))


def check_ideal_loop(scn: Scenario) -> None:
    """Refuse a scenario with thrusters, a current or sensors: the frontier is measured against the optimum of
    the paper's ideal loop (exact state, still water, f applied as B f), which has none of them."""
    if scn.realism():
        raise ConfigError(f"scenario '{scn.name}' has {', '.join(scn.realism())}, but the frontier compares with "
                          "the optimum of the ideal loop, which has none; remove them for the frontier (sosmc energy "
                          "and sosmc montecarlo run them)")


def check_controllers(scn: Scenario, controllers) -> tuple[str, ...]:
    """The frontier's controller families, validated (an unknown name is a one-line error)."""
    cs = tuple(controllers)
    if not cs:
        raise ConfigError(f"--controllers is empty; choose from {', '.join(FRONTIER_CONTROLLERS)}")
    for c in cs:
        if c not in FRONTIER_CONTROLLERS:
            raise ConfigError(f"unknown controller '{c}' in --controllers; choose from {', '.join(FRONTIER_CONTROLLERS)}")
    return cs


# family -> (its sweep, whose scales), for the families traced by one gain scale
SCALED_FAMILIES = {"pid": (pid_sweep, "bandwidth_scales"), "nmpc": (nmpc_sweep, "nmpc_scales")}


@dataclasses.dataclass
class FrontierResult:
    scenario: str
    table: "object"             # pandas DataFrame, columns COLUMNS (+ optimiser columns)
    optima: list                # OptimalResult per Q scale, smallest first
    gaps: dict                  # family -> efficiency gap at its operating point (scale 1: paper's delta, lambda;
                                # the PID's default bandwidth)
    wall_s: float


def efficiency_gap(effort: float, rms_mm: float, frontier_rms, frontier_effort) -> float:
    """effort / E_opt(rms), E_opt interpolated log-log on the optimal frontier; NaN outside its range."""
    r = np.asarray(frontier_rms, float)
    e = np.asarray(frontier_effort, float)
    ok = np.isfinite(r) & np.isfinite(e) & (r > 0) & (e > 0)
    r, e = r[ok], e[ok]
    if len(r) < 2 or not np.isfinite(rms_mm) or rms_mm < r.min() or rms_mm > r.max():
        return float("nan")
    o = np.argsort(r)
    e_opt = np.exp(np.interp(np.log(rms_mm), np.log(r[o]), np.log(e[o])))
    return float(effort / e_opt)


def check_delta_scales(scn: Scenario, scales) -> None:
    """Refuse delta scales that take a per-input step delta to 1 or beyond (the step would reverse the force)."""
    top = float(np.max(np.asarray(scn.controller("sosmc").delta)))
    bad = [float(s) for s in scales if float(s) * top >= 1.0]
    if bad:
        raise ConfigError(f"--delta-scales {max(bad):g} takes the scenario's largest delta ({top:g}) to "
                          f"{max(bad) * top:g}, but delta must stay below 1 (a larger step reverses the force); "
                          f"use scales below {1.0 / top:.4g}")


def frontier(scn: Scenario, *, dt: float = DEFAULT_DT, delta_scales=DEFAULT_DELTA_SCALES,
             lambda_scales=DEFAULT_LAMBDA_SCALES, costates=DEFAULT_COSTATES, q_scales=DEFAULT_Q_SCALES,
             opt_dt: float = DEFAULT_OPT_DT, opt_method: str = "ddp", opt_maxiter: int | None = None,
             opt_polish: int | None = None, controllers=DEFAULT_CONTROLLERS,
             bandwidth_scales=DEFAULT_BANDWIDTH_SCALES, nmpc_scales=DEFAULT_NMPC_SCALES,
             progress: Callable[[str], None] | None = None) -> FrontierResult:
    """All frontier families of one scenario (see the module docstring); ``controllers`` the controller families
    (smc, sosmc, pid, nmpc); ``dt`` for the controllers' sweeps, ``opt_dt``
    for the optimum (RK4 step and control grid), solved by ``opt_method`` (:func:`sosmc.studies.optimal.optimal`) with at
    most ``opt_maxiter`` iterations per Q scale (``opt_polish``: L-BFGS only); None: the solver's defaults
    (:data:`sosmc.studies.optimal.SOLVER_DEFAULTS`)."""
    import pandas as pd

    from .optimal import ddp_solver, optimal

    if not dt > 0 or not opt_dt > 0:
        raise ConfigError("--dt and --opt-dt must be > 0")
    if opt_method not in METHODS:
        raise ConfigError(f"unknown optimum method '{opt_method}'; choose from {', '.join(METHODS)}")
    say = progress or (lambda msg: None)
    check_ideal_loop(scn)
    controllers = check_controllers(scn, controllers)
    check_multiple(scn.t_final, opt_dt, "t_final", step_name="--opt-dt")  # before the sweeps, not after them
    if "sosmc" in controllers:
        check_delta_scales(scn, delta_scales)
        if not tuple(costates):
            raise ConfigError(f"--costates is empty; choose from {', '.join(COSTATE_MODES)} (or leave sosmc out of "
                              "--controllers)")
    scales_of = dict(bandwidth_scales=bandwidth_scales, nmpc_scales=nmpc_scales)
    t0 = time.perf_counter()
    rows = []

    def add(family, scales, results, plant="scenario", extra=None):
        for s, r in zip(scales, results):
            rows.append(dict(scenario=scn.name, family=family, scale=float(s), plant=plant, dt=dt, **r,
                             **(extra or {})))

    nominal = scn.plant_uncertainty("none")
    if "smc" in controllers:
        say(f"{scn.name}: SMC over lambda scale")
        add("smc", lambda_scales, lambda_sweep(scn, lambda_scales, dt))
    if "sosmc" in controllers:
        for c in costates:
            say(f"{scn.name}: SOSMC ({c}) over delta scale")
            add(f"sosmc_{c}", delta_scales, delta_sweep(scn, delta_scales, c, dt))
    for fam, (run, key) in SCALED_FAMILIES.items():
        if fam in controllers:
            say(f"{scn.name}: {fam.upper()} over {key[:-7].replace('_', ' ')} scale")
            add(fam, scales_of[key], run(scn, scales_of[key], dt))
    # the same on the nominal plant, the model the optimum is optimised on (the like-for-like gap)
    if "smc" in controllers:
        say(f"{scn.name}: SMC on the nominal plant")
        add("smc_nominal", lambda_scales, lambda_sweep(scn, lambda_scales, dt, nominal), plant="none")
    if "sosmc" in controllers:
        say(f"{scn.name}: SOSMC (windowed) on the nominal plant")
        add("sosmc_windowed_nominal", delta_scales, delta_sweep(scn, delta_scales, "windowed", dt, nominal),
            plant="none")
    for fam, (run, key) in SCALED_FAMILIES.items():
        if fam in controllers:
            say(f"{scn.name}: {fam.upper()} on the nominal plant")
            add(f"{fam}_nominal", scales_of[key], run(scn, scales_of[key], dt, nominal), plant="none")
    optima = []
    F = None
    solver = ddp_solver(scn, opt_dt, opt_dt) if opt_method == "ddp" else None  # compiled once for all Q
    # homotopy from the SMC history: the most accurate (largest Q) optimum starts from SMC, each
    # smaller Q starts from the previous optimum
    for q in sorted(q_scales, reverse=True):
        say(f"{scn.name}: optimum for Q x {q:g}")
        res = optimal(scn, q_scale=float(q), dt=opt_dt, control_dt=opt_dt, method=opt_method, maxiter=opt_maxiter,
                      polish_iter=opt_polish, F_init=F, solver=solver,
                      progress=lambda m, q=q: say(f"{scn.name}: optimum for Q x {q:g}: {m}"))
        F = res.F
        optima.append(res)
        rep = res.report
        info = dict(J=rep.J, J_smc=rep.J0, grad_norm=rep.grad_norm, grad_norm0=rep.grad_norm0,
                    grad_norm_v=rep.grad_norm_v, grad_norm_v0=rep.grad_norm_v0, decrement=rep.decrement,
                    method=rep.method, iterations=rep.iterations, converged=rep.converged, solver_wall_s=rep.wall_s)
        cl = {k: res.closed_loop_metrics[k] for k in COLUMNS[4:11] if k in res.closed_loop_metrics}
        nm = {k: res.nominal_metrics[k] for k in COLUMNS[4:11] if k in res.nominal_metrics}
        rows.append(dict(scenario=scn.name, family="optimal", scale=float(q), plant="scenario", dt=opt_dt,
                         failed=False, **cl, **info))
        rows.append(dict(scenario=scn.name, family="optimal_nominal", scale=float(q), plant="none", dt=opt_dt,
                         failed=False, **nm, **info))
    table = pd.DataFrame(rows)
    opt = table[table.family == "optimal"]
    opt_nom = table[table.family == "optimal_nominal"]

    def gap_of(r):
        if r.family.startswith("optimal"):
            return np.nan
        o = opt_nom if r.plant == "none" else opt  # compare on the same plant
        return efficiency_gap(r.effort, r.path_error_rms_mm, o.path_error_rms_mm, o.effort)

    table["efficiency_gap"] = [gap_of(r) for r in table.itertuples()]
    gaps = {}
    for r in table.itertuples():
        if np.isclose(r.scale, 1.0) and not r.family.startswith("optimal") and not r.family.startswith("nmpc"):
            gaps[r.family] = float(r.efficiency_gap)
    # the NMPC has no paper operating point: its point is the Q/U scale whose RMS path error is nearest that of
    # the paper's SOSMC (else SMC) on the same plant, the like-for-like comparison
    for fam, anchor in (("nmpc", ("sosmc_windowed", "smc")), ("nmpc_nominal", ("sosmc_windowed_nominal",
                                                                                 "smc_nominal"))):
        rows = table[(table.family == fam) & np.isfinite(table.path_error_rms_mm)]
        ref = [a for a in anchor if a in gaps]
        if len(rows) and ref:
            at = table[(table.family == ref[0]) & np.isclose(table.scale, 1.0)].path_error_rms_mm.iloc[0]
            near = rows.iloc[int(np.argmin(np.abs(np.log(rows.path_error_rms_mm / at))))]
            gaps[fam] = float(near.efficiency_gap)
    optima.sort(key=lambda o: o.q_scale)  # solved from the largest Q down; reported from the smallest up
    return FrontierResult(scn.name, table, optima, gaps, time.perf_counter() - t0)


# --------------------------------------------------------------------------- the study (``sosmc frontier``)
@dataclasses.dataclass
class DeltaTuning:
    """delta tuned for the paper-delta SOSMC's average path error (``target_mm``) on one scenario:
    ``result``, or ``error`` (why no delta met the bound)."""

    target_mm: float
    result: TuneResult | None
    error: str | None = None


@dataclasses.dataclass
class FrontierStudy:
    """The frontiers of several scenarios, their delta tunings and the files written."""

    out: Path
    results: list                       # FrontierResult per scenario
    tunes: dict                         # scenario name -> DeltaTuning (with tune_delta)
    summary: dict                       # summary.json: scenario -> {"gaps": family -> efficiency gap}
    files: list


def frontier_study(scenarios, out, *, dt: float = DEFAULT_DT, tune_delta: bool = True, report: bool = True,
                   progress: Callable[[str], None] | None = None, **options) -> FrontierStudy:
    """The frontier of each scenario (a :class:`Scenario` or its name/path) in the folder ``out``.

    Writes ``frontier_<name>.png`` per scenario, ``frontier.parquet``, ``report.md`` (with ``report``) and
    ``summary.json`` (the efficiency gaps). With ``tune_delta`` it also tunes delta for the paper-delta
    SOSMC's average path error (:func:`sosmc.studies.tune.tune` at ``dt``) and writes ``<name>_tuned.toml``;
    a tuning that finds no delta is recorded, not raised. ``options``: the keyword arguments of
    :func:`frontier` (``delta_scales``, ``q_scales``, ``opt_method``, ...).
    """
    from .run import simulate
    from .tune import tune

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out '{out}' exists and is not a folder")
    scns = [load_scenario(s) if isinstance(s, str) else s for s in scenarios]
    names = [scn.name for scn in scns]
    for name in names:
        if names.count(name) > 1:
            given = list(dict.fromkeys(scn.source or scn.name for scn in scns if scn.name == name))
            if len(given) == 1:
                raise ConfigError(f"the scenario '{name}' is given {names.count(name)} times; give each scenario once")
            # different arguments (a built-in and a copy of it, two files) with one name: their outputs, named
            # after it (frontier_<name>.png, its rows), would be one scenario's
            raise ConfigError(f"the scenarios {' and '.join(repr(g) for g in given)} have the same name '{name}', "
                              "which names their outputs; give each scenario once, or give one of them another "
                              "'name' in its file")
    for scn in scns:  # refuse an unknown or unavailable controller, or a delta step >= 1, before any sweep runs
        check_ideal_loop(scn)
        check_controllers(scn, options.get("controllers", DEFAULT_CONTROLLERS))
        if "sosmc" in options.get("controllers", DEFAULT_CONTROLLERS):
            check_delta_scales(scn, options.get("delta_scales", DEFAULT_DELTA_SCALES))
    say = progress or (lambda msg: None)
    results, tunes, files = [], {}, []
    for scn in scns:
        res = frontier(scn, dt=dt, progress=say, **options)
        results.append(res)
        figure(res, out / f"frontier_{scn.name}.png")
        files.append(out / f"frontier_{scn.name}.png")
        if tune_delta and "sosmc" in options.get("controllers", DEFAULT_CONTROLLERS):
            say(f"{scn.name}: tuning delta")
            target = simulate(scn, "sosmc", record=False).metrics["path_error_avg_mm"]
            try:
                tr = tune(scn, path_error_mm=target, dt=dt, progress=lambda m, s=scn: say(f"{s.name}: tune: {m}"))
                tr.scenario.write(out / f"{scn.name}_tuned.toml")
                files.append(out / f"{scn.name}_tuned.toml")
                tunes[scn.name] = DeltaTuning(target, tr)
            except SosmcError as exc:
                tunes[scn.name] = DeltaTuning(target, None, str(exc))
    write_table(results, out / "frontier.parquet")
    files.append(out / "frontier.parquet")
    summary = {res.scenario: dict(gaps=res.gaps) for res in results}
    if report:
        atomic_write_text(out / "report.md", report_markdown(results, tunes))
        files.append(out / "report.md")
    atomic_write_text(out / "summary.json", json_text(summary))  # a gap that is n/a (NaN) as null
    files.append(out / "summary.json")
    return FrontierStudy(out, results, tunes, summary, files)
