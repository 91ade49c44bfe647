"""The paper's metrics (SPEC §8): control effort and Eq. 27, path and yaw errors, mechanical work.

The running sums are accumulated inside the compiled loop (:func:`sosmc.sim.loop.closed_loop`);
this module names them, converts them, and computes the same quantities from a recorded
time series (used to cross-check the in-loop sums).
"""

from __future__ import annotations

import numpy as np

from ..model.ops import pose_errors
from ..model.reference import RefPoint
from ..model.vehicle import Vehicle

# key -> (unit, description); the order is the order of every table
METRICS = {
    "effort": ("N^2 s", "control effort: integral of f'f dt over the actuated inputs"),
    "path_error_max_mm": ("mm", "maximum path error |p - p_d|"),
    "path_error_avg_mm": ("mm", "time-average path error"),
    "x_error_avg_mm": ("mm", "time-average |x - x_d| (Fig. 4(b))"),
    "yaw_error_max_deg": ("deg", "maximum yaw error |psi - psi_d| (wrapped)"),
    "yaw_error_avg_deg": ("deg", "time-average yaw error"),
    "mechanical_work_J": ("J", "mechanical work: integral of |f' B' nu| dt"),
}


def effort_improvement(effort_smc: float, effort_sosmc: float) -> float:
    """(E_SMC - E_SOSMC) / E_SMC x 100 % (Eq. 27)."""
    return float((effort_smc - effort_sosmc) / effort_smc * 100.0)


def scalar_metrics(metrics: dict) -> dict[str, float]:
    """The scalar metrics of one run as plain floats, in the order of ``METRICS``."""
    return {k: float(np.asarray(metrics[k])) for k in METRICS}


def _trapezoid_mean(y: np.ndarray) -> float:
    return float((y.sum() - 0.5 * (y[0] + y[-1])) / (len(y) - 1))


def metrics_from_series(t, pos, pos_d, psi, psi_d, f, nu_act) -> dict[str, float]:
    """The §8 metrics from recorded samples (f held over each step; the last sample's f is not integrated)."""
    h = np.diff(t)
    d = pos - pos_d
    e_path = np.sqrt((d**2).sum(-1))
    e_yaw = np.abs(np.angle(np.exp(1j * (psi - psi_d))))
    return {
        "effort": float(((f[:-1] ** 2).sum(-1) * h).sum()),
        "path_error_max_mm": 1e3 * float(e_path.max()),
        "path_error_avg_mm": 1e3 * _trapezoid_mean(e_path),
        "x_error_avg_mm": 1e3 * _trapezoid_mean(np.abs(d[:, 0])),
        "yaw_error_max_deg": float(np.degrees(e_yaw.max())),
        "yaw_error_avg_deg": float(np.degrees(_trapezoid_mean(e_yaw))),
        "mechanical_work_J": float((np.abs((f[:-1] * nu_act[:-1]).sum(-1)) * h).sum()),
    }


def tracking_errors(veh: Vehicle, x, rp: RefPoint):
    """(path error |p - p_d| in m, wrapped yaw error in rad, |x - x_d| in m) at one instant (§8)."""
    return pose_errors(veh, x, rp.eta)
