"""The random plants of a study and the table of one chunk of runs.

Run ``i`` of a study with seed ``s`` uses the plant ``draw_random(fold_in(PRNGKey(s), i))``, so a
run's plant depends only on (seed, i), whatever the chunking, the scheduler or an interruption. A
scenario's realism settings (thrusters, ``[current]``, ``[sensors]``; docs/realism.md) apply to every
run. Run i's current and sensor noise come from its stream key ``S_i = fold_in(fold_in(PRNGKey(s), i),
STREAMS)`` (the current from ``fold_in(S_i, 1)``, the noise from ``fold_in(S_i, 2)``:
:func:`~sosmc.sim.batch.keyed`), the same for SMC and SOSMC; the scenario's own ``seed`` of
``[current]`` and ``[sensors]`` is not used.
"""

from __future__ import annotations

import functools
import json

import jax
import numpy as np

from ...io.scenarios import load_scenario
from ...model.plant import Uncertainty, draw_random
from ...sim.conditions import STREAMS
from ...sim.metrics import METRICS
from .spec import CONTROLLERS, StudySpec

_NU = ("u", "v", "w", "p", "q", "r")
_XYZ = ("x", "y", "z")
# draw parameter -> component labels (the Uncertainty fields draw_random sets)
_PARAM_LABELS = {
    "payload": _NU, "d_quad": _NU, "d_restoring": None, "d_coriolis": "coriolis",
    "d_mass": None, "d_r_G": _XYZ, "d_inertia": _XYZ, "d_added_mass": _NU,
}


def draws(spec: StudySpec, start: int, count: int, bounds=None) -> Uncertainty:
    """The plants of runs start .. start+count-1 (batched; run i from fold_in(PRNGKey(seed), i)); ``bounds``:
    ``spec.bounds()``, if at hand."""
    bounds = spec.bounds() if bounds is None else bounds
    return _draw(jax.random.PRNGKey(spec.seed), bounds, np.arange(start, start + count, dtype=np.int64))


@jax.jit
def _draw(base, bounds, idx):
    """One compiled program for a chunk's draws (op by op, the first chunk took seconds to dispatch)."""
    return jax.vmap(lambda i: draw_random(jax.random.fold_in(base, i), bounds))(idx)


def _param_columns(spec: StudySpec, b=None):
    """(column name, field, flat index) of every drawn parameter whose bound is not zero (``b``: spec.bounds())."""
    b = spec.bounds() if b is None else b
    cols = []
    for field, labels in _PARAM_LABELS.items():
        from_reference = field in ("payload", "d_quad", "d_restoring", "d_coriolis")
        if (b.hi if from_reference else b.table2_scale) == 0:
            continue  # not drawn: identically zero
        base = np.asarray(getattr(b.reference if from_reference else b.table2, field))
        flat = base.reshape(-1)
        for j in np.flatnonzero(flat):
            if labels is None:
                col = field
            elif labels == "coriolis":
                r, c, k = np.unravel_index(j, base.shape)
                col = f"{field}_{_NU[r]}{_NU[c]}_{_NU[k]}"
            else:
                col = f"{field}_{labels[j]}"
            cols.append((col, field, int(j)))
    return cols


def _units(exponents: dict) -> str:
    """UDUNITS string of a product of powers, e.g. {"N": 1, "s": 2, "m": -1} -> "N s2 m-1"."""
    parts = [f"{u}{'' if e == 1 else e}" for u, e in exponents.items() if e != 0]
    return " ".join(parts) or "1"


def _force_units(i: int) -> dict:
    """The generalised force of DOF i: N (surge, sway, heave) or N m (roll, pitch, yaw)."""
    return {"N": 1, "m": 1 if i >= 3 else 0}


def _over_velocity(ex: dict, j: int) -> dict:
    """ex divided by the units of the body velocity nu_j (m s-1 or rad s-1)."""
    ex = dict(ex)
    key = "m" if j < 3 else "rad"
    ex[key] = ex.get(key, 0) - 1
    ex["s"] = ex.get("s", 0) + 1
    return ex


_E = "at e(t) = 1; the plant's is this times e(t) = amplitude |sin(frequency t)|"


def _param_field(col: str, field: str, j: int) -> tuple[str, str]:
    """(units, description) of the draw-parameter column ``col`` (entry ``j`` of Uncertainty.``field``)."""
    if field == "payload":
        return ("kg" if j < 3 else "kg m2"), f"payload added to the mass matrix entry M_{_NU[j]}{_NU[j]} {_E}"
    if field == "d_quad":
        return (_units(_over_velocity(_over_velocity(_force_units(j), j), j)),
                f"extra quadratic drag coefficient d_{_NU[j]} (damping force d |{_NU[j]}| {_NU[j]}), constant")
    if field == "d_restoring":
        return "N m", ("extra metacentric restoring moment c (roll moment c cos(theta) sin(phi), pitch moment "
                       "c sin(theta)), constant")
    if field == "d_coriolis":
        r, c, k = np.unravel_index(j, (6, 6, 6))
        return (_units(_over_velocity(_over_velocity(_force_units(int(r)), int(c)), int(k))),
                f"coefficient of {_NU[k]} in entry ({_NU[r]}, {_NU[c]}) of the extra Coriolis matrix Delta C(nu), "
                "constant")
    if field == "d_mass":
        return "kg", f"deviation of the rigid-body mass (changes the weight, not the buoyancy) {_E}"
    if field == "d_r_G":
        return "m", f"deviation of the centre of gravity's {_XYZ[j]} coordinate (body frame) {_E}"
    if field == "d_inertia":
        return "kg m2", f"deviation of the moment of inertia I_{_XYZ[j]}{_XYZ[j]} about the body origin {_E}"
    if field == "d_added_mass":
        return ("kg" if j < 3 else "kg m2"), f"deviation of the added-mass entry M_A {_NU[j]}{_NU[j]} {_E}"
    raise ValueError(f"no description for the draw parameter {field}")


def table_fields(spec: StudySpec) -> dict[str, tuple[str, str]]:
    """(units, description) of every column of a study's table (``runs.parquet`` and its chunks)."""
    from ...io.results import input_units
    from ...io.tables import udunits

    veh = load_scenario(spec.scenario).vehicle
    fields = {"run": ("1", "run index i; its plant is draw_random(fold_in(PRNGKey(seed), i))"),
              "seed": ("1", "seed of the study")}
    for col, field, j in _param_columns(spec):
        fields[col] = _param_field(col, field, j)
    for kind in spec.controllers:
        name = kind.upper()
        for key, (unit, text) in METRICS.items():
            fields[f"{kind}_{key}"] = (udunits(unit), f"{name}: {text} (NaN if the run diverged)")
        for inp, unit in zip(veh.inputs, input_units(veh)):
            fields[f"{kind}_effort_{inp}"] = ("N2 s" if unit == "N" else "N2 m2 s",
                                              f"{name}: effort of input {inp}, integral of {inp}^2 dt (NaN if the run diverged)")
        fields[f"{kind}_diverged"] = ("1", f"{name}: true if the run diverged (its state left the range where the model is valid)")
        fields[f"{kind}_divergence_time_s"] = ("s", f"{name}: time the run diverged (NaN if it did not)")
    fields["effort_improvement_pct"] = ("percent", "(effort SMC - effort SOSMC) / effort SMC x 100 (Eq. 27); NaN "
                                        "where either diverged")
    fields["diverged"] = ("1", "true if any controller's run diverged")
    return fields


def _setup(spec_json: str):
    """What every chunk of a study shares: the spec, its scenario (its files read and checked), the draws'
    bounds, the initial state, the step, the steps, and each controller prepared with its reference table.

    Every loop is traced first, on the shapes of a chunk (:func:`~sosmc.sim.batch.simulate_batch` with
    ``prepare``), so that its C compiler runs in the background while the tables and the draws are computed
    and compiled; the first chunk then finds the kernels built, or waits less for them."""
    from ...sim.batch import simulate_batch
    from ...sim.loop import reference_table

    spec = StudySpec.from_dict(json.loads(spec_json))
    scn = load_scenario(spec.scenario)
    dt = spec.step or scn.dt
    n_steps = int(round((spec.t_final or scn.t_final) / dt))
    x0 = scn.initial_state()
    bounds = spec.bounds()
    common = _batch_options(spec, scn, dt, n_steps, 0)
    made = {kind: scn.controller(kind, spec.costate) for kind in spec.controllers}
    tabulate = lambda ctrl: reference_table(scn.vehicle, scn.reference, ctrl, x0, dt=dt, n_steps=n_steps,  # noqa: E731
                                            record=False, numerics=spec.numerics)
    shape = jax.eval_shape(lambda: draws(spec, 0, spec.chunk_size, bounds))
    for ctrl in made.values():
        simulate_batch(scn.vehicle, shape, scn.reference, ctrl, x0, prepare=True,
                       table=jax.eval_shape(lambda: tabulate(ctrl)), **common)
    ctrls = {kind: (ctrl, tabulate(ctrl)) for kind, ctrl in made.items()}
    return spec, scn, bounds, x0, ctrls, dt, n_steps


def _batch_options(spec: StudySpec, scn, dt: float, n_steps: int, start: int) -> dict:
    """The :func:`~sosmc.sim.batch.simulate_batch` options of the chunk whose first run is ``start``: the
    scenario's realism conditions, shared, with each run's own current and noise streams where it has them."""
    control_every = 1 if scn.control_dt is None else int(round(scn.control_dt / dt))
    options = dict(dt=dt, n_steps=n_steps, batched=("unc",), chunk_size=spec.chunk_size, control_every=control_every,
                   numerics=spec.numerics)
    cond = scn.replace(dt=dt).conditions()
    if cond is not None and (cond.current is not None or cond.sensors is not None):
        options["streams"] = stream_keys(spec, start, spec.chunk_size)
    return dict(options, conditions=cond)


def stream_keys(spec: StudySpec, start: int, count: int):
    """The stream keys of runs start .. start+count-1, fold_in(fold_in(PRNGKey(seed), i), STREAMS)."""
    return _streams(jax.random.PRNGKey(spec.seed), np.arange(start, start + count, dtype=np.int64))


@jax.jit
def _streams(base, idx):
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(base, i), STREAMS))(idx)


@functools.lru_cache(maxsize=2)
def _study_setup(spec_json: str, study: str):
    """:func:`_setup` once per study and process (about 65 ms when it ran in every chunk)."""
    return _setup(spec_json)


def run_chunk(spec_dict: dict, chunk: int, study: str | None = None):
    """Simulate chunk ``chunk`` of a study and return its rows (a pandas DataFrame); runs on any worker.

    ``study``: a token naming one study; the chunks of a study that run in one process then share what they
    would all make alike (the scenario read once, at the first of them). None reads everything afresh."""
    import pandas as pd

    from ...sim.batch import simulate_batch

    key = json.dumps(spec_dict, sort_keys=True)
    spec, scn, bounds, x0, ctrls, dt, n_steps = _setup(key) if study is None else _study_setup(key, study)
    lo = chunk * spec.chunk_size
    hi = min(spec.runs, lo + spec.chunk_size)
    unc = draws(spec, lo, spec.chunk_size, bounds)  # always a full chunk: one compiled shape for every chunk
    rows: dict[str, np.ndarray] = {"run": np.arange(lo, hi), "seed": np.full(hi - lo, spec.seed)}
    for col, field, j in _param_columns(spec, bounds):
        rows[col] = np.asarray(getattr(unc, field)).reshape(spec.chunk_size, -1)[: hi - lo, j]
    veh = scn.vehicle
    common = _batch_options(spec, scn, dt, n_steps, lo)
    for kind in spec.controllers:
        ctrl, table = ctrls[kind]
        res = simulate_batch(veh, unc, scn.reference, ctrl, x0, table=table, **common)
        for key in METRICS:
            rows[f"{kind}_{key}"] = np.asarray(res.metrics[key])[: hi - lo]
        eff = np.asarray(res.metrics["effort_input"])[: hi - lo]
        for i, name in enumerate(veh.inputs):
            rows[f"{kind}_effort_{name}"] = eff[:, i]
        failed = np.asarray(res.failed)[: hi - lo]
        rows[f"{kind}_diverged"] = failed
        rows[f"{kind}_divergence_time_s"] = np.where(failed, np.asarray(res.fail_step)[: hi - lo] * dt, np.nan)
    if set(CONTROLLERS) <= set(spec.controllers):
        e0, e1 = rows["smc_effort"], rows["sosmc_effort"]
        rows["effort_improvement_pct"] = (e0 - e1) / e0 * 100.0  # Eq. 27; NaN where either diverged
    rows["diverged"] = np.any([rows[f"{k}_diverged"] for k in spec.controllers], axis=0)
    return pd.DataFrame(rows)
