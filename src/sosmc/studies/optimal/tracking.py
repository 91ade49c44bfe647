"""The SMC run the optimum starts from, and the optimum tracked by SMC on the scenario's plant.

Both are configurations of the one closed loop (:func:`sosmc.sim.loop.closed_loop`): the SMC on
the nominal plant with the force held over the control grid, and the optimum tracker
(:class:`sosmc.control.Tracker`) on the scenario's plant.
"""

from __future__ import annotations

import jax
import numpy as np

from ..._jax import jnp
from ...control.smc import smc_force
from ...control.tracker import Tracker
from ...errors import DivergenceError
from ...model.plant import Uncertainty
from ...sim.loop import closed_loop
from ...sim.metrics import path_statistics
from .problem import OptimalResult


def smc_history(scn, dt: float, control_dt: float, uncertainty: str = "none"):
    """The SMC closed loop's forces at every RK4 step (n_steps, m) and its states (n_steps + 1, nx)."""
    ctrl = scn.controller("smc")
    n_steps = int(round(scn.t_final / dt))
    out = closed_loop(scn.vehicle, scn.plant_uncertainty(uncertainty), scn.reference, ctrl, scn.initial_state(),
                      dt=dt, n_steps=n_steps, record=True)
    if bool(out.failed):
        raise DivergenceError(f"the SMC run of '{scn.name}' diverged at dt = {dt:g} s; try a smaller --dt")
    return np.asarray(out.records["f"][:-1]), np.asarray(out.records["x"])


def _smc_feedback(veh, ctrl, rps):
    """f_SMC(x(t_k)) against the reference at control step k (the L-BFGS solver's stabilised coordinates)."""
    return lambda x, k: smc_force(veh, ctrl, x, jax.tree_util.tree_map(lambda a: a[k], rps)).f


def smc_start(scn, ctrl, x0, dt: float, every: int, K: int):
    """The SMC history on the control grid (K, m): the closed loop on the nominal plant, f held over ``every``
    RK4 steps of ``dt`` (the optimum's start; v = 0 of the stabilised coordinates)."""
    out = closed_loop(scn.vehicle, Uncertainty.zero(), scn.reference, ctrl, x0, dt=dt, n_steps=K * every,
                      control_every=every, record=True, record_every=every)
    if bool(out.failed):
        raise DivergenceError(f"the SMC run of '{scn.name}' diverged at dt = {dt:g} s; try a smaller --dt")
    return out.records["f"][:K]


def closed_loop_tracking(scn, res: OptimalResult, uncertainty: str | None = None, seed: int | None = None) -> dict:
    """Run the optimum on the scenario's (uncertain) plant with the :class:`~sosmc.control.Tracker`:
    f = f* + f_SMC(x; x*) - f_SMC(x*; x*), the SMC (Eq. 16-19, the scenario's gains) tracking x*(t).

    RK4 at the optimum's ``dt``, f held per step. Returns the metrics of docs/metrics.md (and RMS path error) against the
    scenario's reference x_d.
    """
    veh = scn.vehicle
    n = veh.n_free
    every = int(round(res.control_dt / res.dt))
    tracker = Tracker(smc=scn.controller("smc"), xs=jnp.asarray(res.x), fs=jnp.repeat(jnp.asarray(res.F), every, 0))
    out = closed_loop(veh, scn.plant_uncertainty(uncertainty, seed), scn.reference, tracker, jnp.asarray(res.x[0]),
                      dt=res.dt, n_steps=res.F.shape[0] * every, record=True)
    if bool(out.failed):
        raise DivergenceError(f"the optimum tracked by SMC diverged on the '{scn.uncertainty}' plant")
    metrics = path_statistics(veh, np.asarray(out.records["x"]), res.xd[:, n:], res.t)
    metrics["effort"] = float(out.metrics["effort"])
    metrics["mechanical_work_J"] = float(out.metrics["mechanical_work_J"])
    return metrics
