"""delta tuning: the per-input SOSMC step (Eq. 26) of least effort that meets accuracy bounds.

minimise  E(delta) = ∫ f'f dt   over delta in [0, delta_max]^m, delta_max < 1 (a step delta >= 1 reverses
the force it is meant to reduce: f = (1 - delta U) f_SMC)
subject to  path_error_avg <= E_b,  [path_error_max <= P_b],  [yaw_error_avg <= A_b]
on the scenario's plant and, with ``robust = N``, also on N random plants (docs/uncertainty.md ``random``,
seeds 1..N); the effort minimised is the mean over those plants.

Method: a derivative-free, batched pattern search. Each generation is one ``vmap``-ed closed loop
over (candidate delta x plant). Why not gradients: the peak-error bound and the worst case over
plants are max-functions (non-smooth), a candidate that diverges must simply count as infeasible
(a gradient method would see NaN), and with m = 5 parameters a batch of a few dozen candidates per
generation costs about as much as one reverse-mode pass through a 20 000-step simulation.

The search runs at a coarser step ``dt`` (default 0.05 s; the errors at 0.05 s and 0.01 s agree to
a few per cent for these scenarios). The winner is then re-checked by a fresh
:func:`sosmc.studies.run.simulate` (and the robust plants at the scenario's own step); if the fine
check misses a bound, the bounds used by the search are tightened by the observed ratio and the
search is refined (at most ``retries`` times). If nothing meets the bounds a :class:`SosmcError`
says so.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from .._jax import jnp
from ..sim.batch import simulate_batch, stack
from ..errors import ConfigError, SosmcError
from ..io.scenarios import Scenario
from ..sim.loop import check_multiple


@dataclasses.dataclass
class Bounds:
    path_error_mm: float
    peak_path_error_mm: float | None = None
    yaw_error_deg: float | None = None

    def violation(self, m: dict) -> np.ndarray:
        """Relative violation per run (0 when met): max over the bounds of (value / bound - 1)+."""
        v = np.maximum(0.0, m["path_error_avg_mm"] / self.path_error_mm - 1.0)
        if self.peak_path_error_mm is not None:
            v = np.maximum(v, m["path_error_max_mm"] / self.peak_path_error_mm - 1.0)
        if self.yaw_error_deg is not None:
            v = np.maximum(v, m["yaw_error_avg_deg"] / self.yaw_error_deg - 1.0)
        return np.where(np.isfinite(v), v, np.inf)

    def scaled(self, s: float) -> "Bounds":
        f = lambda b: None if b is None else b * s  # noqa: E731
        return Bounds(self.path_error_mm * s, f(self.peak_path_error_mm), f(self.yaw_error_deg))


@dataclasses.dataclass
class TuneResult:
    scenario: Scenario          # the tuned scenario (write it with .write(path))
    delta: np.ndarray           # tuned delta on the actuated inputs
    delta_paper: np.ndarray
    tuned: dict                 # fresh-simulation metrics of the tuned delta (scenario plant, scenario dt)
    paper: dict                 # the same for the scenario's own (paper) delta
    smc: dict                   # the same for SMC
    robust: dict | None         # worst case over the robust plants at the scenario's dt (tuned delta)
    evaluations: int
    generations: int
    wall_s: float
    dt_search: float


ROBUST_PLANTS = 10_000  # the most random plants a search simulates at each of its steps


def _plants(scn: Scenario, robust: int):
    uncs = [scn.plant_uncertainty()]
    uncs += [scn.plant_uncertainty("random", seed=s) for s in range(1, robust + 1)]
    return uncs


def evaluate(scn: Scenario, deltas: np.ndarray, uncs, *, dt: float, costate: str | None = None) -> dict:
    """In-loop metrics (arrays of shape (n_candidates, n_plants)) of SOSMC with each delta on each plant."""
    check_multiple(scn.t_final, dt, "t_final", step_name="--dt")
    base = scn.controller("sosmc", costate)
    C, P = len(deltas), len(uncs)
    ctrls = [base.replace(delta=jnp.asarray(d)) for d in deltas for _ in range(P)]
    plants = [u for _ in range(C) for u in uncs]
    control_every = 1
    if scn.control_dt is not None:  # as the fresh simulation holds the force
        check_multiple(scn.control_dt, dt, "control_dt", step_name="--dt")
        control_every = int(round(scn.control_dt / dt))
    try:  # the scenario's thrusters, current and sensors, as the fresh simulation runs them
        conditions = scn.replace(dt=dt).conditions()
    except ConfigError as exc:  # e.g. the sensors' period is no multiple of the search's step
        raise ConfigError(f"at the search's step --dt = {dt:g}: {exc}; choose a --dt that fits (the scenario's "
                          f"own dt = {scn.dt:g} does)") from None
    out = simulate_batch(scn.vehicle, stack(plants), scn.reference, stack(ctrls), scn.initial_state(), dt=dt,
                         n_steps=int(round(scn.t_final / dt)), batched=("ctrl", "unc"), control_every=control_every,
                         conditions=conditions)
    m = {k: np.asarray(out.metrics[k]).reshape(C, P) for k in
         ("effort", "path_error_avg_mm", "path_error_max_mm", "yaw_error_avg_deg", "yaw_error_max_deg")}
    failed = np.asarray(out.failed).reshape(C, P)
    for k in m:
        m[k] = np.where(failed, np.nan, m[k])
    return m


def _score(m: dict, bounds: Bounds):
    viol = bounds.violation(m).max(axis=1)          # worst plant
    ok = np.isfinite(m["effort"])
    n_ok = ok.sum(axis=1)                           # mean over the plants that did not diverge; inf if none
    effort = np.where(n_ok > 0, np.where(ok, m["effort"], 0.0).sum(axis=1) / np.maximum(n_ok, 1), np.inf)
    return viol, effort


def _search(scn, bounds, uncs, *, dt, costate, delta_max, population, generations, rng, say, x_start=None):
    m_in = scn.controller("sosmc").delta.shape[0]
    paper = np.asarray(scn.controller("sosmc").delta)
    cands = [np.zeros(m_in), paper] + [np.clip(paper * s, 0, delta_max) for s in (0.5, 1.5, 2.0, 3.0)]
    if x_start is not None:
        cands.append(np.asarray(x_start))
    while len(cands) < population:
        cands.append(rng.uniform(0, delta_max, m_in))
    X = np.array(cands)
    best = None
    n_eval = 0
    sigma = 0.25 * delta_max
    for g in range(generations):
        m = evaluate(scn, X, uncs, dt=dt, costate=costate)
        n_eval += X.shape[0] * len(uncs)
        viol, eff = _score(m, bounds)
        # rank: feasible by effort, then infeasible by violation
        key = np.where(viol <= 0, eff, np.inf)
        i = int(np.argmin(key)) if np.isfinite(key).any() else int(np.argmin(viol))
        cand = (viol[i], eff[i], X[i].copy())
        if best is None or (cand[0] <= 0 and (best[0] > 0 or cand[1] < best[1])) or (best[0] > 0 and cand[0] < best[0]):
            best = cand
        say(f"generation {g + 1}/{generations}: best effort {best[1]:.4g}"
            + ("" if best[0] <= 0 else f" (bounds missed by {100 * best[0]:.1f} %)"))
        if g == generations - 1:
            break
        x0 = best[2]
        moves = [x0 + sigma * e for e in np.eye(m_in)] + [x0 - sigma * e for e in np.eye(m_in)]
        while len(moves) < population:
            moves.append(x0 + sigma * rng.standard_normal(m_in))
        X = np.clip(np.array(moves), 0.0, delta_max)
        sigma *= 0.6
    return best, n_eval


def _fresh(scn: Scenario, costate) -> dict:
    from .run import simulate

    return simulate(scn, "sosmc", costate=costate, record=False).metrics


def tune(scn: Scenario, *, path_error_mm: float, peak_path_error_mm: float | None = None,
         yaw_error_deg: float | None = None, robust: int = 0, costate: str | None = None, dt: float = 0.05,
         delta_max: float = 0.99, population: int = 16, generations: int = 6, retries: int = 2, seed: int = 0,
         progress: Callable[[str], None] | None = None) -> TuneResult:
    """Find the per-input delta of least effort meeting the bounds (module docstring); re-checked fresh."""
    from .run import simulate

    for v, nm in ((path_error_mm, "--path-error-mm"), (peak_path_error_mm, "--peak-path-error-mm"),
                  (yaw_error_deg, "--yaw-error-deg")):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ConfigError(f"{nm} must be > 0 (got {v})")
    if not 0 <= robust <= ROBUST_PLANTS:
        raise ConfigError(f"--robust must be 0 <= N <= {ROBUST_PLANTS} (got {robust}): each step of the search "
                          "simulates every plant; for a wider check of the tuned gains run "
                          "'sosmc montecarlo' on the tuned scenario")
    if not dt > 0:
        raise ConfigError(f"dt must be > 0 (got {dt})")
    if not 0 < delta_max < 1:
        raise ConfigError(f"delta_max must be in (0, 1) (got {delta_max}): a step delta >= 1 reverses the force "
                          "it is meant to reduce (Eq. 26)")
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    bounds = Bounds(float(path_error_mm), peak_path_error_mm, yaw_error_deg)
    uncs = _plants(scn, robust)
    veh = scn.vehicle
    rng = np.random.default_rng(seed)
    search_bounds = bounds
    n_eval = 0
    x_start = None
    gens = 0
    for attempt in range(retries + 1):
        best, n = _search(scn, search_bounds, uncs, dt=dt, costate=costate, delta_max=delta_max,
                          population=population, generations=generations, rng=rng, say=say, x_start=x_start)
        n_eval += n
        gens += generations
        if best[0] > 0:
            raise SosmcError(
                f"no delta in [0, {delta_max:g}] per input meets the bounds on '{scn.name}'"
                + (f" across {robust} random plants" if robust else "")
                + f" (the closest candidate misses them by {100 * best[0]:.1f} %); loosen the bounds")
        delta = best[2]
        tuned_scn = with_delta(scn, delta)
        say("re-checking by a fresh simulation at the scenario's step")
        fresh = _fresh(tuned_scn, costate)
        fresh_rob = None
        worst = fresh
        if robust:
            mm = evaluate(tuned_scn, delta[None], uncs, dt=scn.dt, costate=costate)
            fresh_rob = {k: float(np.nanmax(v)) if not np.isnan(v).any() else float("nan") for k, v in mm.items()}
            worst = {k: max(fresh[k], fresh_rob[k]) for k in ("path_error_avg_mm", "path_error_max_mm",
                                                              "yaw_error_avg_deg")}
        v = float(bounds.violation({k: np.asarray([worst[k]]) for k in worst})[0])
        if v <= 0:
            break
        # the fine step misses a bound: tighten the search bounds by the observed ratio and refine
        search_bounds = search_bounds.scaled(1.0 / (1.0 + v) * 0.99)
        x_start = delta
        say(f"fresh check missed a bound by {100 * v:.2f} %; refining with tighter bounds")
    else:
        raise SosmcError(f"the tuned delta met the bounds at dt = {dt:g} s but not in the fresh simulation at "
                         f"dt = {scn.dt:g} s after {retries} refinements; loosen the bounds or tune with a smaller dt")
    paper = simulate(scn, "sosmc", costate=costate, record=False).metrics
    smc = simulate(scn, "smc", record=False).metrics
    del veh
    return TuneResult(tuned_scn, np.asarray(delta), np.asarray(scn.controller("sosmc").delta), fresh, paper, smc,
                      fresh_rob, n_eval, gens, time.perf_counter() - t0, dt)


def with_delta(scn: Scenario, delta) -> Scenario:
    """The scenario with delta (on the actuated inputs) written back as the per-DOF X, Y, Z, K, M, N vector."""
    veh = scn.vehicle
    delta = [float(d) for d in np.asarray(delta)]
    m = veh.B.shape[1]
    if len(scn.gains.delta) == 6 and m != 6:
        full = list(scn.gains.delta)
        for d, i in zip(delta, veh.free):
            full[i] = d
        for i in veh.locked:
            full[i] = 0.0
        delta = full
    name = scn.name if scn.name.endswith("_tuned") else f"{scn.name}_tuned"
    return scn.replace(gains=dataclasses.replace(scn.gains, delta=tuple(delta)), name=name,
                       description=f"{scn.description} [delta tuned by sosmc tune]")
