"""The energy study (``sosmc energy``): SMC and SOSMC under five realism conditions, with the electrical energy metered.

Each condition is a set of realism options (:mod:`sosmc.sim.conditions`); every one keeps the vehicle's
thruster layout in the loop so that the electrical energy (thrusters and hotel load) is counted:

- ``ideal``: the paper's loop (B f, still water, exact state), the thrusters only metering (``meter=True``);
- ``thrusters``: the force allocated to the thrusters, which saturate and lag;
- ``current``: ideal actuation in the ocean current;
- ``noise``: ideal actuation, the controllers fed the noisy measurement;
- ``all``: thrusters, current and noise together.

The current and the sensors are the scenario's ``[current]`` and ``[sensors]`` where it has them, else
:data:`DEFAULT_CURRENT` and :data:`DEFAULT_SENSORS` (assumed values, documented below and in summary.json).
Run i of a random condition draws its current and noise from ``fold_in(PRNGKey(seed), i)`` (via
:func:`sosmc.sim.batch.keyed`), the same draw for SMC and SOSMC, so their difference is paired;
a condition with nothing random (``ideal``, ``thrusters``) is run once (n = 1).

Outputs in the folder (:func:`run_energy`): ``energy.parquet`` (one row per condition, controller and
run), ``summary.json`` (means and 95 % confidence intervals; the paired SOSMC - SMC gains) and, unless
``figures=False``, ``figures/energy_bars.png`` and ``figures/thruster_power.png``
(:mod:`sosmc.io.energy_figures`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .._jax import jax, jnp
from .._version import __version__
from ..errors import ConfigError
from ..io.conditions import CurrentSpec, SensorSpec
from ..io.files import atomic_write_text, json_text, make_output_folder, remove_made
from ..io.scenarios import load_scenario
from ..io.tables import TEXT, udunits, write_parquet
from ..io.toml import check_seconds, check_seed
from ..sim.batch import check_memory, keyed, scenario_batch
from ..sim.loop import check_multiple, check_steps, closed_loop, table_rows
from ..sim.metrics import ENERGY_METRICS, METRICS
from .extras import require
from .montecarlo.statistics import describe

CONTROLLERS = ("smc", "sosmc")

# name -> (actuation, with the current, with the sensors, what it is)
CONDITIONS = {
    "ideal": ("ideal", False, False, "the paper's loop: ideal actuation B f, still water, the exact state fed back; "
              "the thruster layout only meters the electrical energy of the (unlimited) allocated thrusts"),
    "thrusters": ("thrusters", False, False, "the force allocated to the thrusters, which saturate, lag and are "
                  "rate limited; still water, exact state"),
    "current": ("ideal", True, False, "ideal actuation (metered) in the ocean current; exact state"),
    "noise": ("ideal", False, True, "ideal actuation (metered), still water, the controllers fed the noisy "
              "sampled measurement"),
    "all": ("thrusters", True, True, "thrusters, the ocean current and the noisy measurement together"),
}
# the richest first: the thruster-power figure shows the first of these that was requested
RICHNESS = ("all", "thrusters", "noise", "current", "ideal")

# ASSUMED (the paper has no current): a weak steady tidal current of 0.11 m/s (about 0.2 kn) flowing
# north-north-east, a typical survey-site value, horizontal; well below the AUV-150's 1-2 m/s cruise but a
# third of the 0.25-0.5 m/s at which the paper's survey paths are flown.
DEFAULT_CURRENT = CurrentSpec(
    velocity=(0.10, 0.05, 0.0),
    # ASSUMED: the speed wanders by about a quarter of itself (0.03 m/s) ...
    speed_sigma=0.03,
    # ... over a couple of minutes (120 s), the scale of turbulent eddies at survey depth
    speed_tau=120.0,
    # ASSUMED: the direction wanders by 15 deg, over the same 120 s
    direction_sigma_deg=15.0,
    direction_tau=120.0,
    # ASSUMED: the controllers are not told the current (the paper's controllers have no current input)
    known=False,
)
# ASSUMED (the paper feeds back the exact state): the controllers read the navigation filter's solution
# (INS aided by a DVL and a depth sensor) at 10 Hz (dt = 0.1 s), whose sample-to-sample noise is that of a
# survey-grade fibre-optic INS: velocity 0.003 m/s (a DVL's 0.3 % of the 0.4 m/s survey speed, filtered),
# rates 0.02 deg/s, position 0.02 m horizontally (the filtered solution is smooth; its slow drift, metres an
# hour, is not modelled), depth 0.01 m (0.01 % of a 100 m pressure sensor), roll and pitch 0.02 deg, heading
# 0.05 deg. Raw sensors fed back unfiltered (e.g. a USBL's 0.1 m) cost far more energy (README, "Energy on a
# real vehicle").
DEFAULT_SENSORS = SensorSpec(
    dt=0.1,
    velocity_sigma=(0.003, 0.003, 0.003, 0.02, 0.02, 0.02),
    pose_sigma=(0.02, 0.02, 0.01, 0.02, 0.02, 0.05),
)

RUNS_BOUND = 10_000  # per random condition: beyond it the 95 % CI narrows by < 1 % per 200 runs and a
#                      200 s lawn-mower study takes days on a CPU; split the study over several --seed values
FIGURE_SAMPLES = 2000  # the thruster-power figure's run is recorded at about this many instants

# the metrics of the table, in its order
TABLE_METRICS = ("effort", "mechanical_work_J", "thruster_energy_Wh", "energy_Wh", "endurance_h", "path_error_avg_mm",
                 "path_error_max_mm", "yaw_error_avg_deg", "yaw_error_max_deg", "saturated_share")
_ALL_METRICS = {**METRICS, **ENERGY_METRICS}


def table_fields() -> dict:
    """``{column: (units, description)}`` of energy.parquet (io.tables.write_parquet's metadata)."""
    fields = {
        "condition": (TEXT, "realism condition: " + ", ".join(CONDITIONS)),
        "controller": (TEXT, "smc or sosmc"),
        "run": ("1", "draw index i: the current and the noise come from fold_in(PRNGKey(seed), i); 0 for a "
                "condition with nothing random"),
        "failed": ("1", "true if the run left the model's validity (diverged); its metrics are then missing"),
    }
    for k in TABLE_METRICS:
        unit, text = _ALL_METRICS[k]
        fields[k] = (udunits(unit), text)
    return fields


@dataclasses.dataclass(frozen=True)
class EnergySpec:
    """The settings of an energy study (all validated by :func:`make_spec`)."""

    scenario: str
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    runs: int = 8
    seed: int = 0
    controllers: tuple[str, ...] = CONTROLLERS
    t_final: float | None = None
    dt: float | None = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["conditions"], d["controllers"] = list(self.conditions), list(self.controllers)
        return d


def parse_conditions(text) -> tuple[str, ...]:
    """A comma list (or sequence) of condition names, validated, in the order given, without repeats."""
    items = [c.strip() for c in text.split(",")] if isinstance(text, str) else [str(c).strip() for c in text]
    items = [c for c in items if c]
    if not items:
        raise ConfigError(f"--conditions is empty; give a comma list of {', '.join(CONDITIONS)}")
    bad = [c for c in items if c not in CONDITIONS]
    if bad:
        raise ConfigError(f"unknown condition(s) {', '.join(repr(c) for c in bad)} in --conditions; choose from "
                          f"{', '.join(CONDITIONS)}")
    return tuple(dict.fromkeys(items))


def study_scenario(scn):
    """The scenario with its own ``[current]`` / ``[sensors]`` or, where it has none, the study's defaults; and
    where each came from (``scenario`` or ``assumed``)."""
    origin = {"current": "scenario" if scn.current is not None else "assumed (study default)",
              "sensors": "scenario" if scn.sensors is not None else "assumed (study default)"}
    return scn.replace(current=scn.current or DEFAULT_CURRENT, sensors=scn.sensors or DEFAULT_SENSORS), origin


def make_spec(scenario: str, *, conditions="ideal,thrusters,current,noise,all", runs: int = 8, seed: int = 0,
              controller: str = "both", t_final: float | None = None, dt: float | None = None) -> EnergySpec:
    """Validate an energy study's settings; every error names the option and the fix (before any work)."""
    conds = parse_conditions(conditions)
    if isinstance(runs, bool) or not isinstance(runs, int):
        raise ConfigError(f"--runs must be a whole number (got {runs!r})")
    if runs < 1 or runs > RUNS_BOUND:
        raise ConfigError(f"--runs must be 1 <= runs <= {RUNS_BOUND} (got {runs}); for more draws split the study "
                          "over several --seed values")
    seed = check_seed(seed, "--seed")
    if controller not in ("smc", "sosmc", "both"):
        raise ConfigError(f"unknown --controller '{controller}'; choose smc, sosmc or both")
    t_final, dt = check_seconds(t_final, "--t-final"), check_seconds(dt, "--dt")
    scn = load_scenario(scenario)
    if scn.thrusters is None:
        raise ConfigError(f"the energy study meters the thrusters' electrical energy, but vehicle '{scn.vehicle_spec}' "
                          "has no '[[thrusters]]'; add a thruster layout and '[power]' to the vehicle file (see the "
                          "auv150 preset) or use a scenario of the auv150")
    if scn.numerics != "exact":
        raise ConfigError(f"scenario '{scn.name}' uses numerics '{scn.numerics}'; thrusters, a current and sensors run "
                          "with numerics \"exact\" (a held control) only; use a scenario with numerics = \"exact\"")
    h = dt if dt is not None else scn.dt
    tf = t_final if t_final is not None else scn.t_final
    names = ("--t-final" if t_final is not None else "t_final", "--dt" if dt is not None else "dt")
    check_multiple(tf, h, *names)
    check_steps(tf, h, *names)
    if scn.control_dt is not None:
        check_multiple(scn.control_dt, h, "control_dt", "--dt" if dt is not None else "dt")
    if any(CONDITIONS[c][2] for c in conds):
        sensors = (scn.sensors or DEFAULT_SENSORS).dt
        try:
            check_multiple(sensors, h, "the sensors' sample period", "--dt" if dt is not None else "dt")
        except ConfigError as exc:
            raise ConfigError(f"{exc}; choose a --dt that divides {sensors:g} s (or leave out 'noise' and 'all')") \
                from None
    return EnergySpec(scenario=scenario, conditions=conds, runs=int(runs), seed=int(seed),
                      controllers=CONTROLLERS if controller == "both" else (controller,), t_final=t_final, dt=dt)


def is_random(scn, condition: str) -> bool:
    """Whether a condition draws anything: a current or sensor noise with a non-zero standard deviation."""
    _, cur, sen, _ = CONDITIONS[condition]
    random_current = cur and (scn.current.speed_sigma > 0 or scn.current.direction_sigma_deg > 0)
    random_noise = sen and (max(scn.sensors.velocity_sigma) > 0 or max(scn.sensors.pose_sigma) > 0)
    return bool(random_current or random_noise)


def condition_of(scn, condition: str):
    """The loop's :class:`~sosmc.sim.conditions.Conditions` of a condition (the thrusters always metering)."""
    actuation, cur, sen, _ = CONDITIONS[condition]
    return scn.conditions(actuation=actuation, current=cur, sensors=sen, meter=True)


def stream_keys(seed: int, n: int):
    """Run i's key fold_in(PRNGKey(seed), i), i < n (the same for SMC and SOSMC: paired draws)."""
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(n))


def draws(spec: EnergySpec, scn) -> dict:
    """The number of runs of each condition: ``spec.runs`` for a random one, 1 for one with nothing random."""
    return {c: spec.runs if is_random(scn, c) else 1 for c in spec.conditions}


def _rows(condition, controller, res) -> list[dict]:
    rows = []
    for i in range(len(res.failed)):
        row = {"condition": condition, "controller": controller, "run": i, "failed": bool(res.failed[i])}
        row.update({k: float(res.metrics[k][i]) for k in TABLE_METRICS})
        rows.append(row)
    return rows


def _pairs(table, condition) -> dict:
    """Paired SOSMC - SMC differences of one condition (over the runs where neither diverged)."""
    t = table[table["condition"] == condition]
    smc = t[t["controller"] == "smc"].set_index("run")
    sos = t[t["controller"] == "sosmc"].set_index("run")
    ok = ~(smc["failed"] | sos["failed"])
    smc, sos = smc[ok], sos[ok]
    saved = smc["energy_Wh"] - sos["energy_Wh"]
    added = sos["endurance_h"] - smc["endurance_h"]
    eq27 = (smc["effort"] - sos["effort"]) / smc["effort"] * 100.0
    return {"n": int(ok.sum()),
            "energy_saved_Wh": _mean_ci(saved), "thruster_energy_saved_Wh": _mean_ci(smc["thruster_energy_Wh"]
                                                                                     - sos["thruster_energy_Wh"]),
            "endurance_added_h": _mean_ci(added), "endurance_added_min": _mean_ci(added * 60.0),
            "effort_improvement_pct": _mean_ci(eq27),
            "path_error_avg_change_mm": _mean_ci(sos["path_error_avg_mm"] - smc["path_error_avg_mm"])}


def _mean_ci(values) -> dict:
    d = describe(values)
    return {"mean": d["mean"], "ci95": d["ci95"], "n": d["n"]}


def summarize(table, spec: EnergySpec, scn, origin: dict, n_draws: dict) -> dict:
    """summary.json: the settings, the condition definitions, every assumed number, the statistics."""
    thr = scn.thrusters
    h = spec.dt if spec.dt is not None else scn.dt
    tf = spec.t_final if spec.t_final is not None else scn.t_final
    conds = {}
    for c in spec.conditions:
        actuation, cur, sen, text = CONDITIONS[c]
        conds[c] = {"definition": text, "actuation": actuation, "metered": True,
                    "current": _unseeded(scn.current) if cur else None,
                    "sensors": _unseeded(scn.sensors) if sen else None,
                    "random": is_random(scn, c), "n": n_draws[c],
                    "note": None if is_random(scn, c) else "nothing random: run once (n = 1), no confidence interval"}
    s = {
        "sosmc_version": __version__,
        "scenario": {"name": scn.name, "description": scn.description, "vehicle": scn.vehicle_spec,
                     "t_final_s": tf, "dt_s": h, "uncertainty": scn.uncertainty, "numerics": scn.numerics},
        "settings": spec.to_dict(),
        "conditions": conds,
        "assumed": {
            "current": {**_unseeded(scn.current), "source": origin["current"],
                        "note": "run i's current is drawn from fold_in(fold_in(PRNGKey(seed), i), 1); the "
                                "scenario's own current seed is not used"},
            "sensors": {**_unseeded(scn.sensors), "source": origin["sensors"],
                        "note": "run i's noise is drawn from fold_in(fold_in(PRNGKey(seed), i), 2)"},
            "thrusters": {"source": f"vehicle '{scn.vehicle_spec}' (its [[thrusters]] and [power])",
                          "names": list(thr.names), "forward_N": _list(thr.forward), "reverse_N": _list(thr.reverse),
                          "time_constant_s": _list(thr.time_constant), "rate_limit_N_per_s": _list(thr.rate_limit),
                          "power_coeff_W_per_N1.5": _list(thr.power_coeff), "tabulated": _list(thr.tabulated),
                          "hotel_W": float(thr.hotel), "battery_Wh": float(thr.capacity)},
        },
        "statistics": {},
        "paired": {},
        "diverged": {},
    }
    for c in spec.conditions:
        s["statistics"][c], s["diverged"][c] = {}, {}
        for k in spec.controllers:
            t = table[(table["condition"] == c) & (table["controller"] == k)]
            s["diverged"][c][k] = int(t["failed"].sum())
            s["statistics"][c][k] = {"n": int(len(t)), "failed": int(t["failed"].sum()),
                                     **{m: _mean_ci(t.loc[~t["failed"], m]) for m in TABLE_METRICS}}
        if set(CONTROLLERS) <= set(spec.controllers):
            s["paired"][c] = _pairs(table, c)
    return s


def _unseeded(spec) -> dict:
    """A current or sensor spec's values without its seed (the study draws from its own --seed)."""
    d = spec.to_dict()
    d.pop("seed", None)
    return d


def _list(a):
    """An array as a JSON list, an infinite limit (none) as null."""
    a = np.asarray(a)
    if a.dtype.kind == "f":
        return [float(v) if np.isfinite(v) else None for v in a.ravel()]
    return a.tolist()


def divergence_line(summary: dict) -> str | None:
    """Which condition/controller diverged and how many (None if no run did)."""
    parts = []
    for c, per in summary["diverged"].items():
        for k, n in per.items():
            if n:
                parts.append(f"{c}/{k.upper()} {n} of {summary['statistics'][c][k]['n']}")
    return ", ".join(parts) or None


def _record_every(n_steps: int) -> int:
    r = max(1, n_steps // FIGURE_SAMPLES)
    while n_steps % r:
        r -= 1
    return r


def record_run(scn, controller: str, condition: str, seed: int, *, t_final: float, dt: float):
    """Run 0 of a condition under one controller, recorded (every few steps: about FIGURE_SAMPLES instants).

    Returns (records, record step in s); ``records["power"]`` (T, p) is each thruster's electrical power (W).
    """
    cond = condition_of(scn, condition)
    one = keyed(cond, stream_keys(seed, 1)[0])
    n_steps = int(round(t_final / dt))
    every = _record_every(n_steps)
    control_every = 1 if scn.control_dt is None else int(round(scn.control_dt / dt))
    out = closed_loop(scn.vehicle, scn.plant_uncertainty(), scn.reference, scn.controller(controller),
                      scn.initial_state(), dt=dt, n_steps=n_steps, record_every=every, control_every=control_every,
                      record=True, numerics=scn.numerics, conditions=one)
    return {k: np.asarray(v) for k, v in jax.device_get(out.records).items()}, every * dt


def run_energy(spec: EnergySpec, out: str | Path, *, figures: bool = True,
               progress: Callable[[int, int, str], None] | None = None) -> dict:
    """Run the study; write ``energy.parquet``, ``summary.json`` and the figures in ``out``; return the summary.

    ``progress(done, total, label)`` after each batch of runs (``label``: the condition and controller running
    next, or "" at the end). Diverged runs do not stop the study: their rows have ``failed`` true and no
    metrics, and ``summary["diverged"]`` counts them per condition and controller (:func:`divergence_line`).
    """
    require("pyarrow", "sosmc energy (its Parquet table)")
    out = Path(out)
    scn, origin = study_scenario(load_scenario(spec.scenario))
    dt = spec.dt if spec.dt is not None else scn.dt
    t_final = spec.t_final if spec.t_final is not None else scn.t_final
    n_steps = int(round(t_final / dt))  # before --out is made: one run and its table must fit
    check_memory(scn.vehicle, n_steps, 1, table_rows(scn.controller("sosmc"), dt, n_steps, record=False),
                 fix="a shorter --t-final or a larger --dt")
    scn = scn.replace(dt=dt, t_final=t_final)  # the conditions (sensor period in steps, lag check) at the study's step
    made = make_output_folder(out)
    try:
        return _study(spec, scn, origin, out, dt, t_final, figures, progress)
    except BaseException:  # an error or a Ctrl-C before anything was written: no empty --out is left behind
        remove_made(made)
        raise


def _study(spec: EnergySpec, scn, origin, out: Path, dt: float, t_final: float, figures: bool, progress) -> dict:
    """The runs, the table, the figures and the summary of :func:`run_energy` (its checks done, ``out`` made)."""
    import pandas as pd

    n_draws = draws(spec, scn)
    total = sum(n_draws.values()) * len(spec.controllers)
    tell = progress or (lambda _d, _t, _l: None)
    start = time.perf_counter()
    rows, done = [], 0
    jobs = [(c, k) for c in spec.conditions for k in spec.controllers]
    for c, k in jobs:
        label = f"{c}/{k.upper()}"
        tell(done, total, label)
        keys = stream_keys(spec.seed, n_draws[c])

        def chunk(d, _b, base=done, label=label):
            tell(base + d, total, label)

        res = scenario_batch(scn, k, conditions=condition_of(scn, c), streams=keys, t_final=t_final, dt=dt,
                             on_chunk=chunk)
        rows += _rows(c, k, res)
        done += n_draws[c]
    tell(done, total, "")
    table = pd.DataFrame(rows, columns=list(table_fields()))
    write_parquet(table, out / "energy.parquet", table_fields())
    summary = summarize(table, spec, scn, origin, n_draws)
    summary["wall_time_s"] = time.perf_counter() - start
    if figures:
        from ..io.energy_figures import write_figures

        shown = next(c for c in RICHNESS if c in spec.conditions)
        records = {}
        for k in spec.controllers:
            recs, every_s = record_run(scn, k, shown, spec.seed, t_final=t_final, dt=dt)
            records[k] = recs
        summary["figures"] = [str(p.name) for p in write_figures(summary, records, every_s, shown, scn.thrusters.names,
                                                                 out / "figures")]
        summary["power_figure"] = {"condition": shown, "run": 0}
    else:  # an earlier study's figures in this folder would no longer describe its tables
        from ..io.energy_figures import FIGURES

        for name in FIGURES:
            (out / "figures" / name).unlink(missing_ok=True)
    summary["wall_time_s"] = time.perf_counter() - start
    atomic_write_text(out / "summary.json", json_text(summary))
    return summary


__all__ = ["CONDITIONS", "CONTROLLERS", "DEFAULT_CURRENT", "DEFAULT_SENSORS", "EnergySpec", "RUNS_BOUND",
           "TABLE_METRICS", "condition_of", "divergence_line", "draws", "is_random", "make_spec",
           "parse_conditions", "record_run", "run_energy", "stream_keys", "study_scenario", "summarize",
           "table_fields"]
