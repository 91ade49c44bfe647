"""The random plants of a study and the table of one chunk of runs.

Run ``i`` of a study with seed ``s`` uses the plant ``draw_random(fold_in(PRNGKey(s), i))``, so a
run's plant depends only on (seed, i), whatever the chunking, the scheduler or an interruption.
"""

from __future__ import annotations

import jax
import numpy as np

from ..._jax import jnp
from ...io.scenarios import load_scenario
from ...model.plant import Uncertainty, draw_random
from ...sim.metrics import METRICS
from .spec import CONTROLLERS, StudySpec

_NU = ("u", "v", "w", "p", "q", "r")
_XYZ = ("x", "y", "z")
# draw parameter -> component labels (the Uncertainty fields draw_random sets)
_PARAM_LABELS = {
    "payload": _NU, "d_quad": _NU, "d_restoring": None, "d_coriolis": "coriolis",
    "d_mass": None, "d_r_G": _XYZ, "d_inertia": _XYZ, "d_added_mass": _NU,
}


def draws(spec: StudySpec, start: int, count: int) -> Uncertainty:
    """The plants of runs start .. start+count-1 (batched; run i from fold_in(PRNGKey(seed), i))."""
    base = jax.random.PRNGKey(spec.seed)
    bounds = spec.bounds()
    idx = jnp.arange(start, start + count)
    return jax.vmap(lambda i: draw_random(jax.random.fold_in(base, i), bounds))(idx)


def _param_columns(spec: StudySpec):
    """(column name, field, flat index) of every drawn parameter whose bound is not zero."""
    b = spec.bounds()
    cols = []
    for field, labels in _PARAM_LABELS.items():
        from_reference = field in ("payload", "d_quad", "d_restoring", "d_coriolis")
        if (b.hi if from_reference else b.table2_scale) == 0:
            continue  # not drawn: identically zero
        base = np.asarray(getattr(b.reference if from_reference else b.table2, field))
        flat = base.reshape(-1)
        name = field[2:] if field.startswith("d_") else field
        for j in np.flatnonzero(flat):
            if labels is None:
                col = name
            elif labels == "coriolis":
                r, c, k = np.unravel_index(j, base.shape)
                col = f"coriolis_{_NU[r]}{_NU[c]}_{_NU[k]}"
            else:
                col = f"{name}_{labels[j]}"
            cols.append((col, field, int(j)))
    return cols


def run_chunk(spec_dict: dict, chunk: int):
    """Simulate chunk ``chunk`` of a study and return its rows (a pandas DataFrame); runs on any worker."""
    import pandas as pd

    from ...sim.batch import simulate_batch

    spec = StudySpec.from_dict(spec_dict)
    scn = load_scenario(spec.scenario)
    dt = spec.step or scn.dt
    t_final = spec.t_final or scn.t_final
    n_steps = int(round(t_final / dt))
    lo = chunk * spec.chunk_size
    hi = min(spec.runs, lo + spec.chunk_size)
    unc = draws(spec, lo, spec.chunk_size)  # always a full chunk: one compiled shape for every chunk
    rows: dict[str, np.ndarray] = {"run": np.arange(lo, hi), "seed": np.full(hi - lo, spec.seed)}
    for col, field, j in _param_columns(spec):
        rows[col] = np.asarray(getattr(unc, field)).reshape(spec.chunk_size, -1)[: hi - lo, j]
    control_every = 1 if scn.control_dt is None else int(round(scn.control_dt / dt))
    veh = scn.vehicle
    for kind in spec.controllers:
        ctrl = scn.controller(kind, spec.costate)
        res = simulate_batch(veh, unc, scn.reference, ctrl, scn.initial_state(), dt=dt, n_steps=n_steps,
                             batched=("unc",), chunk_size=spec.chunk_size, control_every=control_every,
                             numerics=spec.numerics)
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
