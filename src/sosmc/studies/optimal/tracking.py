"""The SMC run the optimum starts from, and the optimum tracked by SMC on the scenario's plant."""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from ...model import _components as C
from ...sim import integrators as integrate
from ..._jax import jnp
from ...control.smc import smc_force
from ...errors import DivergenceError
from ...model.plant import nominal_derivative, plant_derivative
from ...model.reference import RefPoint
from ...sim.loop import closed_loop
from .problem import OptimalResult, path_metrics, stabilised_rollout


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
    return lambda x, k: smc_force(veh, ctrl, x, jax.tree_util.tree_map(lambda a: a[k], rps)).f


@partial(jax.jit, static_argnums=(4, 5))
def _smc_start(veh, ctrl, rps, x0, dt, every):
    """The SMC history on the control grid: the stabilised rollout with v = 0 on the nominal model."""
    V = jnp.zeros((rps.eta.shape[0], veh.B.shape[1]))
    return stabilised_rollout(lambda x, f: nominal_derivative(veh, x, f), _smc_feedback(veh, ctrl, rps), x0, V,
                              dt, every)[1]


def closed_loop_tracking(scn, res: OptimalResult, uncertainty: str | None = None, seed: int | None = None) -> dict:
    """Run the optimum on the scenario's (uncertain) plant: f = f* + f_SMC(x; x*) - f_SMC(x*; x*).

    The SMC (Eq. 16-19, the scenario's gains) tracks the optimal trajectory x*(t): its reference point
    is eta* , nu*, eta*' = J(eta*) nu*, nu*' = F_nu(x*, f*). RK4 at the optimum's ``dt``, f held per step.
    Returns the §8 metrics (and RMS path error) against the scenario's reference x_d.
    """
    veh = scn.vehicle
    n = veh.n_free
    ctrl = scn.controller("smc")
    unc = scn.plant_uncertainty(uncertainty, seed)
    every = int(round(res.control_dt / res.dt))
    f_steps = jnp.repeat(jnp.asarray(res.F), every, axis=0)
    (x_end, failed), (xr, fr) = _track(veh, unc, ctrl, jnp.asarray(res.x), f_steps, res.dt)
    if bool(failed):
        raise DivergenceError(f"the optimum tracked by SMC diverged on the '{scn.uncertainty}' plant")
    xr = np.concatenate([np.asarray(xr), np.asarray(x_end)[None]], 0)
    fr = np.asarray(fr)
    out = path_metrics(veh, xr, res.xd[:, n:], res.t)
    out["effort"] = float(res.dt * np.sum(fr**2))
    return out


@partial(jax.jit, static_argnums=5)
def _track(veh, unc, ctrl, xs, f_steps, h):
    """The loop of :func:`closed_loop_tracking` (arrays as arguments: one compilation per shape and step)."""
    n = veh.n_free

    def refpoint(xk, fk):
        nu_s, eta_s = xk[:n], xk[n:]
        eta_dot = C.stack(C.free(veh, C.kinematics(C.full(veh, eta_s), C.full(veh, nu_s))), xk[0])  # J(eta) nu
        nu_dot = nominal_derivative(veh, xk, fk)[:n]
        return RefPoint(eta=eta_s, eta_dot=eta_dot, nu=nu_s, nu_dot=nu_dot)

    def step(carry, k):
        x, fail = carry
        rp = refpoint(xs[k], f_steps[k])
        f = f_steps[k] + smc_force(veh, ctrl, x, rp).f - smc_force(veh, ctrl, xs[k], rp).f
        t = k * h
        x1 = integrate.rk4(lambda y, tt: plant_derivative(veh, unc, tt, y, f), x, h, (t, t + 0.5 * h, t + h))
        fail = fail | ~jnp.all(jnp.isfinite(x1))
        return (jnp.where(fail, x, x1), fail), (x, f)

    return jax.lax.scan(step, (xs[0], jnp.asarray(False)), jnp.arange(f_steps.shape[0]))
