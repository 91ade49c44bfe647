"""The paper's metrics (docs/metrics.md): control effort and Eq. 27, path and yaw errors, mechanical work.

The running sums are accumulated inside the compiled loop (:func:`sosmc.sim.loop.closed_loop`);
this module names them, converts them, and computes the error metrics of a recorded
trajectory (:func:`path_statistics`, the one place for them outside the loop).
"""

from __future__ import annotations

import jax
import numpy as np

from .._jax import jnp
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
    "mechanical_work_J": ("J", "mechanical work: integral of |tau' nu| dt, tau the force on the vehicle (B f; with thrusters, what they deliver)"),
}
# with a thruster layout (docs/realism.md): the electrical side, in the loop's metrics only then
ENERGY_METRICS = {
    "thruster_energy_Wh": ("Wh", "electrical energy of the thrusters"),
    "energy_Wh": ("Wh", "electrical energy of the thrusters and the hotel load"),
    "endurance_h": ("h", "hours the battery lasts at this run's mean electrical power"),
    "saturated_share": ("1", "share of the time the thrusters, within their limits, could not deliver the demanded "
                        "force"),
}


def effort_improvement(effort_smc: float, effort_sosmc: float) -> float:
    """(E_SMC - E_SOSMC) / E_SMC x 100 % (Eq. 27)."""
    return float((effort_smc - effort_sosmc) / effort_smc * 100.0)


def scalar_metrics(metrics: dict) -> dict[str, float]:
    """The scalar metrics of one run as plain floats, in the order of ``METRICS`` (then ``ENERGY_METRICS``)."""
    return {k: float(np.asarray(metrics[k])) for k in (*METRICS, *ENERGY_METRICS) if k in metrics}


def trapezoid_mean(y, t=None) -> float:
    """Time average of samples y by the trapezoidal rule: at times t, or uniformly spaced when t is None."""
    y = np.asarray(y, dtype=float)
    if t is None:
        return float((y.sum() - 0.5 * (y[0] + y[-1])) / (len(y) - 1))
    t = np.asarray(t, dtype=float)
    return float(np.trapezoid(y, t) / (t[-1] - t[0]))


def error_series(veh: Vehicle, x, eta_d):
    """Path error (m), wrapped yaw error (rad) and |x - x_d| (m) at every sample of x (T, 2n), eta_d (T, n)."""
    e = jax.vmap(lambda xx, ee: pose_errors(veh, xx, ee))(jnp.asarray(x), jnp.asarray(eta_d))
    return tuple(np.asarray(a) for a in e)


def path_statistics(veh: Vehicle, x, eta_d, t=None) -> dict[str, float]:
    """The error metrics (docs/metrics.md) of a sampled trajectory (and the RMS path error): trapezoidal averages, maxima."""
    ep, ey, ex = error_series(veh, x, eta_d)
    return dict(
        path_error_rms_mm=1e3 * np.sqrt(trapezoid_mean(ep**2, t)), path_error_avg_mm=1e3 * trapezoid_mean(ep, t),
        path_error_max_mm=1e3 * float(ep.max()), yaw_error_avg_deg=float(np.degrees(trapezoid_mean(ey, t))),
        yaw_error_max_deg=float(np.degrees(ey.max())), x_error_avg_mm=1e3 * trapezoid_mean(ex, t),
    )


def tracking_errors(veh: Vehicle, x, rp: RefPoint):
    """(path error |p - p_d| in m, wrapped yaw error in rad, |x - x_d| in m) at one instant (docs/metrics.md)."""
    return pose_errors(veh, x, rp.eta)
