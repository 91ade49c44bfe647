"""Energy-accuracy frontiers: effort (Eq. 27's integral of f'f) against tracking error.

Families, all evaluated on the scenario's (uncertain) plant:

- ``smc``: the SMC of Eq. 16-19 with its switching gains lambda scaled (scale 1 = the paper's point);
- ``sosmc_<costate>``: the SOSMC of Eq. 26 with the paper's delta scaled, for each costate mode
  (SPEC §6; scale 0 is SMC exactly);
- ``smc_nominal``, ``sosmc_windowed_nominal``: the same two sweeps on the nominal plant;
- ``optimal``: the SPEC §7 optimum for Q scaled against U (:mod:`sosmc.studies.optimal`), tracked on the
  plant by SMC on the residual; ``optimal_nominal`` is the same history on the nominal model
  (open loop, the model it was optimised on).

The SMC and SOSMC sweeps are one ``vmap`` over the Controller pytree each. RMS path error is
computed here from the recorded states (trapezoidal rule), not in the simulation loop.

The *efficiency gap* of a SOSMC point is its effort divided by the optimal effort at the same RMS
path error, interpolated (log-log) along the ``optimal`` frontier (on the scenario's plant; for the
``*_nominal`` families along ``optimal_nominal``, the like-for-like comparison on the model the optimum
knows); outside the frontier's range of errors it is not extrapolated (NaN). The optima are solved by
DDP to a Newton decrement at the rounding level of J (each row carries ``converged``, |dJ/df| and the
decrement). Each is a local optimum of a nonconvex problem, reached by homotopy from the SMC history,
so its effort is an upper bound on the true least effort and a gap against it a lower bound on the
true gap; converged, that bound is no longer loosened by a solver stopped early.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np

from ..sim.batch import simulate_batch, stack
from ..errors import ConfigError
from ..model.reference import RefPoint
from ..io.scenarios import Scenario
from ..io.files import atomic_write
from ..sim.loop import check_multiple
from ..sim.metrics import tracking_errors

DEFAULT_DELTA_SCALES = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0)
DEFAULT_LAMBDA_SCALES = (0.5, 1.0, 2.0, 4.0)
DEFAULT_Q_SCALES = (1.0, 1e2, 1e3, 1e4, 1e5, 1e6)
COLUMNS = ("scenario", "family", "scale", "plant", "effort", "path_error_rms_mm", "path_error_avg_mm",
           "path_error_max_mm", "yaw_error_avg_deg", "yaw_error_max_deg", "failed", "dt")


def errors_from_records(veh, x, eta_d, dt: float) -> dict:
    """Path / yaw error statistics from recorded states x (T, 2n) and references eta_d (T, n)."""
    ep, ey, _ = jax.vmap(lambda xx, e: tracking_errors(veh, xx, RefPoint(e, None, None, None)))(x, eta_d)
    ep, ey = np.asarray(ep), np.asarray(ey)
    trap = lambda y: float((y.sum() - 0.5 * (y[0] + y[-1])) / (len(y) - 1))  # noqa: E731
    return dict(path_error_rms_mm=1e3 * np.sqrt(trap(ep**2)), path_error_avg_mm=1e3 * trap(ep),
                path_error_max_mm=1e3 * float(ep.max()), yaw_error_avg_deg=float(np.degrees(trap(ey))),
                yaw_error_max_deg=float(np.degrees(ey.max())))


def sweep(scn: Scenario, controllers, *, dt: float, unc=None) -> list[dict]:
    """Run a list of prepared Controllers (same kind and costate) as one vmapped closed loop; metrics per run."""
    check_multiple(scn.t_final, dt, "t_final")
    veh = scn.vehicle
    unc = scn.plant_uncertainty() if unc is None else unc
    out = simulate_batch(veh, unc, scn.reference, stack(controllers), scn.initial_state(), dt=dt,
                         n_steps=int(round(scn.t_final / dt)), batched=("ctrl",), mode="trajectory")
    rows = []
    for i in range(len(controllers)):
        failed = bool(out.failed[i])
        if failed:
            row = {k: float("nan") for k in COLUMNS[4:10]}
        else:
            row = errors_from_records(veh, out.records["x"][i], out.records["eta_d"][i], dt)
            row["effort"] = float(out.metrics["effort"][i])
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


@dataclasses.dataclass
class FrontierResult:
    scenario: str
    table: "object"             # pandas DataFrame, columns COLUMNS (+ optimiser columns)
    optima: list                # OptimalResult per Q scale
    gaps: dict                  # family -> efficiency gap at the paper's delta (scale 1)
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


def frontier(scn: Scenario, *, dt: float = 0.05, delta_scales=DEFAULT_DELTA_SCALES,
             lambda_scales=DEFAULT_LAMBDA_SCALES, costates=("windowed", "receding", "none"),
             q_scales=DEFAULT_Q_SCALES, opt_dt: float = 0.1, opt_method: str = "ddp", opt_maxiter: int | None = None,
             opt_polish: int = 0, progress: Callable[[str], None] | None = None) -> FrontierResult:
    """All frontier families of one scenario (see the module docstring); ``dt`` for SMC/SOSMC, ``opt_dt``
    for the optimum (RK4 step and control grid), solved by ``opt_method`` (:func:`sosmc.studies.optimal.optimal`) with at
    most ``opt_maxiter`` iterations per Q scale (``opt_polish``: L-BFGS only)."""
    import pandas as pd

    from .optimal import METHODS, ddp_solver, optimal

    if not dt > 0 or not opt_dt > 0:
        raise ConfigError("--dt and --opt-dt must be > 0")
    if opt_method not in METHODS:
        raise ConfigError(f"unknown optimum method '{opt_method}'; choose from {', '.join(METHODS)}")
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    rows = []

    def add(family, scales, results, plant="scenario", extra=None):
        for s, r in zip(scales, results):
            rows.append(dict(scenario=scn.name, family=family, scale=float(s), plant=plant, dt=dt, **r,
                             **(extra or {})))

    say(f"{scn.name}: SMC over lambda scale")
    add("smc", lambda_scales, lambda_sweep(scn, lambda_scales, dt))
    for c in costates:
        say(f"{scn.name}: SOSMC ({c}) over delta scale")
        add(f"sosmc_{c}", delta_scales, delta_sweep(scn, delta_scales, c, dt))
    # the same on the nominal plant, the model the optimum is optimised on (the like-for-like gap)
    nominal = scn.plant_uncertainty("none")
    say(f"{scn.name}: SMC and SOSMC (windowed) on the nominal plant")
    add("smc_nominal", lambda_scales, lambda_sweep(scn, lambda_scales, dt, nominal), plant="none")
    add("sosmc_windowed_nominal", delta_scales, delta_sweep(scn, delta_scales, "windowed", dt, nominal),
        plant="none")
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
        cl = {k: res.closed_loop_metrics[k] for k in COLUMNS[4:10] if k in res.closed_loop_metrics}
        nm = {k: res.nominal_metrics[k] for k in COLUMNS[4:10] if k in res.nominal_metrics}
        rows.append(dict(scenario=scn.name, family="optimal", scale=float(q), plant="scenario", dt=opt_dt,
                         failed=False, **cl, **info))
        rows.append(dict(scenario=scn.name, family="optimal_nominal", scale=float(q), plant="none", dt=opt_dt,
                         failed=False, **nm, **info))
    table = pd.DataFrame(rows)
    opt = table[table.family == "optimal"]
    opt_nom = table[table.family == "optimal_nominal"]

    def gap_of(r):
        if not (r.family.startswith("sosmc") or r.family.startswith("smc")):
            return np.nan
        o = opt_nom if r.plant == "none" else opt  # compare on the same plant
        return efficiency_gap(r.effort, r.path_error_rms_mm, o.path_error_rms_mm, o.effort)

    table["efficiency_gap"] = [gap_of(r) for r in table.itertuples()]
    gaps = {}
    for r in table.itertuples():
        if np.isclose(r.scale, 1.0) and (r.family.startswith("sosmc") or r.family.startswith("smc")):
            gaps[r.family] = float(r.efficiency_gap)
    return FrontierResult(scn.name, table, optima, gaps, time.perf_counter() - t0)


# --------------------------------------------------------------------------- outputs
STYLE = {"smc": ("tab:red", "o"), "sosmc_windowed": ("tab:blue", "s"), "sosmc_receding": ("tab:cyan", "^"),
         "sosmc_none": ("tab:purple", "v"), "optimal": ("black", "D"), "optimal_nominal": ("gray", "x"),
         "smc_nominal": ("salmon", "."), "sosmc_windowed_nominal": ("lightblue", ".")}


def figure(res: FrontierResult, path) -> None:
    """Effort against RMS path error, max path error and average yaw error; written atomically (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401

    tab = res.table
    metrics = [("path_error_rms_mm", "RMS path error (mm)"), ("path_error_max_mm", "max path error (mm)"),
               ("yaw_error_avg_deg", "average yaw error (deg)")]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for ax, (col, label) in zip(axes, metrics):
        for fam, (colour, marker) in STYLE.items():
            sub = tab[tab.family == fam].sort_values("scale")
            if not len(sub):
                continue
            name = {"smc": "SMC (lambda scale)", "optimal": "optimum on plant (Q/U)",
                    "optimal_nominal": "optimum, nominal open loop", "smc_nominal": "SMC, nominal plant",
                    "sosmc_windowed_nominal": "SOSMC windowed, nominal plant"}.get(
                fam, f"SOSMC {fam[6:]} (delta scale)")
            ax.plot(sub[col], sub.effort, marker=marker, color=colour, label=name, lw=1.2, ms=5)
            one = sub[np.isclose(sub.scale, 1.0)]
            if len(one) and fam in ("smc", "sosmc_windowed"):
                ax.plot(one[col], one.effort, marker="*", color=colour, ms=15, ls="none")
        ax.set_xlabel(label)
        ax.set_ylabel("effort  (N^2 s)")
        if (tab[col].dropna() > 0).all():
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{res.scenario}: energy-accuracy frontier (stars: the paper's gains)")
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def write_table(res_list, path) -> None:
    import pandas as pd

    tab = pd.concat([r.table for r in res_list], ignore_index=True)
    atomic_write(path, lambda p: tab.to_parquet(p, index=False))
