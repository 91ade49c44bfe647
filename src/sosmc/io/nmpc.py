"""A scenario's optional ``[nmpc]`` table (docs/scenarios.md) and the NMPC it builds (:mod:`sosmc.control.nmpc`)."""

from __future__ import annotations

import numpy as np

from .._jax import jnp
from ..control.nmpc import DEFAULTS, MAX_ITERATIONS, NMPC, NMPCSettings, make_nmpc
from ..errors import ConfigError
from ..model.vehicle import Vehicle
from ..sim.loop import check_multiple
from .toml import Table

MAX_HORIZON_STEPS = 2000  # horizon / dt: the horizon's nodes are held in the controller's state


def nmpc_from_table(t: Table, vehicle: Vehicle) -> NMPCSettings:
    """Validate the ``[nmpc]`` table: each error names its key and the bound."""
    w = t._name
    m = vehicle.B.shape[1]
    horizon = t.number("horizon", DEFAULTS["horizon"], positive=True)
    dt = t.number("dt", DEFAULTS["dt"], positive=True)
    iterations = t.number("iterations", DEFAULTS["iterations"], positive=True, integer=True)
    first = t.number("first_iterations", DEFAULTS["first_iterations"], positive=True, integer=True)
    q_scale = t.number("q_scale", DEFAULTS["q_scale"], positive=True)
    shrinking = t.raw("shrinking", False)
    if not isinstance(shrinking, bool):
        raise ConfigError(f"'{w('shrinking')}' must be true or false (got {shrinking!r})")
    limit = t.raw("force_limit", None)
    if limit is not None:
        limit = tuple(float(v) for v in t.vector("force_limit", m, positive=True, spread=True))
    t.finish()
    for value, key in ((iterations, "iterations"), (first, "first_iterations")):
        if value > MAX_ITERATIONS:
            raise ConfigError(f"'{w(key)}' = {value:g} must be <= {MAX_ITERATIONS} (DDP iterations per control "
                              "instant; a warm-started solve needs a few)")
    if dt > horizon:
        raise ConfigError(f"'{w('dt')}' = {dt:g} s must be <= '{w('horizon')}' = {horizon:g} s")
    check_multiple(horizon, dt, w("horizon"), f"'{w('dt')}'")
    if horizon / dt > MAX_HORIZON_STEPS:
        raise ConfigError(f"'{w('horizon')}' / '{w('dt')}' = {horizon / dt:.3g} steps; use at most "
                          f"{MAX_HORIZON_STEPS} (a larger dt or a shorter horizon)")
    return NMPCSettings(horizon, dt, int(iterations), int(first), q_scale, limit, shrinking)


def nmpc_controller(scn) -> NMPC:
    """The scenario's NMPC: its ``[nmpc]`` settings (defaults if none), Q and U of Eq. 20, on the nominal model;
    the control interval is the scenario's ``control_dt``, else the MPC step."""
    s = scn.nmpc or NMPCSettings()
    check_multiple(s.dt, scn.dt, "nmpc.dt", "the scenario's 'dt'")
    if scn.control_dt is not None:
        check_multiple(scn.control_dt, s.dt, "control_dt", "'nmpc.dt'")
    if scn.t_final < s.dt:
        raise ConfigError(f"'nmpc.dt' = {s.dt:g} s must be <= 't_final' = {scn.t_final:g} s")
    Q, U = scn.cost_weights()
    nmpc = make_nmpc(Q, U, s, scn.control_dt, t_final=scn.t_final)
    if s.force_limit is None and scn.actuation == "thrusters" and scn.thrusters is not None:
        lo, hi = thruster_box(scn.vehicle, scn.thrusters)
        nmpc = nmpc.replace(lo=jnp.asarray(lo), hi=jnp.asarray(hi))
    return nmpc


def thruster_box(veh, thr) -> tuple[np.ndarray, np.ndarray]:
    """The NMPC's force box under ``actuation = "thrusters"`` (no ``force_limit``): per input j, the range of
    f_j that the thrusters reach when they serve that input alone, f = B_r^-1 T_r u with u within its limits.

    An outer bound: a demand on several inputs at once saturates the allocation earlier (the plant still
    gets only what the thrusters deliver, :mod:`sosmc.model.thrusters`).
    """
    A = np.linalg.solve(np.asarray(veh.B_r), np.asarray(thr.T)[list(veh.free), :])  # f per unit thrust (m x p)
    fwd, rev = np.asarray(thr.forward), np.asarray(thr.reverse)
    hi = np.sum(np.maximum(A * fwd, -A * rev), axis=1)
    lo = np.sum(np.minimum(A * fwd, -A * rev), axis=1)
    return lo, hi
