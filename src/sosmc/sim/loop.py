"""Closed-loop simulation: fixed-step RK4 compiled once per configuration (SPEC §10).

The whole run is one ``jax.lax.scan``; the control is computed at the start of each
step and held over it (zero-order hold). The controller's own state (the windowed
SOSMC costate) and the running metrics travel in the scan carry, so a run is a pure
function of its inputs and batches with ``vmap`` (see :mod:`sosmc.sim.batch`).
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import numpy as np

from ..model import _components as C
from .._jax import jnp
from ..control.smc import Controller, smc_force
from ..control.sosmc import costate_rhs, hamiltonian_gradient, prediction_steps, receding_costate, sosmc_force
from ..errors import ConfigError
from ..model.plant import Uncertainty, plant_derivative
from ..model.reference import RefPoint, Reference, reference_point
from ..model.vehicle import Vehicle
from .integrators import rk4
from .metrics import tracking_errors

THETA_LIMIT_DEG = 89.0


class Accumulators(NamedTuple):
    """Running sums of the §8 metrics, updated inside the loop (memory independent of run length)."""

    effort: jax.Array        # sum f'f h                 (Eq. 27 integrand)
    effort_input: jax.Array  # per input: sum f_i^2 h
    work: jax.Array          # sum |f' B' nu| h (mechanical work)
    path_sum: jax.Array
    path_max: jax.Array
    yaw_sum: jax.Array
    yaw_max: jax.Array
    x_sum: jax.Array


class ControlOut(NamedTuple):
    f: jax.Array
    f1: jax.Array
    f2: jax.Array
    f3: jax.Array
    sigma: jax.Array
    P: jax.Array


class Carry(NamedTuple):
    x: jax.Array
    P: jax.Array
    u: ControlOut
    acc: Accumulators
    failed: jax.Array
    fail_step: jax.Array


class Outcome(NamedTuple):
    """What one closed-loop run returns (arrays; batched runs add a leading axis)."""

    x_final: jax.Array
    metrics: dict
    failed: jax.Array
    fail_step: jax.Array
    records: dict | None


def control_law(veh: Vehicle, ref: Reference, ctrl: Controller, x, P, rp: RefPoint, t, ahead=None) -> ControlOut:
    """The controller's output at one instant: SMC (Eq. 16-19) or SOSMC (Eq. 26) with the chosen costate.

    ``ahead``: the reference over the receding horizon, see :func:`~sosmc.control.receding_costate`.
    """
    parts = smc_force(veh, ctrl, x, rp)
    zeros = jnp.zeros_like(x)
    if ctrl.kind == "smc":
        return ControlOut(parts.f, parts.f1, parts.f2, parts.f3, parts.sigma, zeros)
    if ctrl.costate == "windowed":
        P_used = P
    elif ctrl.costate == "receding":
        P_used = receding_costate(veh, ctrl, ref, x, t, ahead)
    else:
        P_used = zeros
    f = sosmc_force(parts.f, hamiltonian_gradient(veh, ctrl, parts.f, P_used), ctrl.delta)
    return ControlOut(f, parts.f1, parts.f2, parts.f3, parts.sigma, P_used)


def _valid(veh: Vehicle, x):
    ok = jnp.all(jnp.isfinite(x))
    if 4 in veh.free:
        theta = x[veh.n_free + veh.free.index(4)]
        ok = ok & (jnp.abs(theta) < np.radians(THETA_LIMIT_DEG))
    return ok


@partial(jax.jit, static_argnames=("dt", "n_steps", "record_every", "control_every", "precompute_reference", "record"))
def closed_loop(veh: Vehicle, unc: Uncertainty, ref: Reference, ctrl: Controller, x0, *, dt: float, n_steps: int,
                record_every: int = 1, control_every: int = 1, precompute_reference: bool = True,
                record: bool = True) -> Outcome:
    """Simulate one closed loop for ``n_steps`` RK4 steps of ``dt`` from ``x0`` (free-DOF state).

    ``ctrl`` must come from :func:`sosmc.control.prepare`. With ``record`` the pre-step
    state, reference, forces and costate are returned every ``record_every`` steps (plus
    the final instant); the metrics are always accumulated in the loop.
    """
    n = veh.n_free
    m = veh.B.shape[1]
    h = dt
    windowed = ctrl.kind == "sosmc" and ctrl.costate == "windowed"
    w_steps = max(1, int(round(ctrl.window / dt)))
    extra = record_every if record else 0  # frozen steps after the end (see the scan below)
    # the receding prediction grid t + k prediction_dt lies on the step grid when prediction_dt / dt is whole:
    # then its reference comes from the table (extended by the horizon) instead of being evaluated in the loop
    ahead_stride = 0
    if ctrl.kind == "sosmc" and ctrl.costate == "receding":
        r = ctrl.prediction_dt / dt
        ahead_stride = int(round(r)) if abs(r - round(r)) < 1e-9 and round(r) >= 1 else 0

    if precompute_reference and windowed:  # the costate's RK4 needs x_d at the half steps too
        half = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(2 * (n_steps + extra) + 1) * (0.5 * h))
        rp_at = lambda i: jax.tree_util.tree_map(lambda a: a[2 * i], half)  # noqa: E731
        xd_at_half = lambda j: jnp.concatenate([half.nu[j], half.eta[j]])  # noqa: E731
    elif precompute_reference:  # (2i) (h/2) == i h exactly, so this table equals the even rows of the one above
        rows = n_steps + extra + 1 + (prediction_steps(ctrl) * ahead_stride if ahead_stride else 0)
        full = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(rows) * h)
        rp_at = lambda i: jax.tree_util.tree_map(lambda a: a[i], full)  # noqa: E731
    else:
        rp_at = lambda i: reference_point(veh, ref, i * h)  # noqa: E731
        xd_at_half = lambda j: reference_point(veh, ref, j * (0.5 * h)).x  # noqa: E731

    def control(x, P, k):
        ahead = (lambda j: rp_at(k + j * ahead_stride)) if ahead_stride and precompute_reference else None
        return control_law(veh, ref, ctrl, x, P, rp_at(k), k * h, ahead)

    def step(carry: Carry, k):
        x, P = carry.x, carry.P
        rp = rp_at(k)
        if control_every == 1:
            u = control(x, P, k)
        else:
            u = jax.lax.cond(k % control_every == 0, lambda: control(x, P, k), lambda: carry.u)
        f = u.f
        t = k * h
        if windowed:
            xd = (rp.x, xd_at_half(2 * k + 1), xd_at_half(2 * k + 2))
            ts = (t, t + 0.5 * h, t + h)

            def aug(z, args):
                xx, PP = z
                tt, xdd = args
                return (plant_derivative(veh, unc, tt, xx, f), costate_rhs(veh, ctrl, xx, xdd, PP))

            x_next, P_next = rk4(aug, (x, P), h, tuple(zip(ts, xd)))
            P_next = jnp.where((k + 1) % w_steps == 0, jnp.zeros_like(P_next), P_next)
        else:
            x_next = rk4(lambda y, tt: plant_derivative(veh, unc, tt, y, f), x, h, (t, t + 0.5 * h, t + h))
            P_next = P
        frozen = k >= n_steps  # the extra steps after the end only record the final instant
        ok = _valid(veh, x_next) | frozen
        newly = (~carry.failed) & (~ok)
        failed = carry.failed | (~ok)
        x_next = jnp.where(failed | frozen, x, x_next)
        P_next = jnp.where(failed | frozen, P, P_next)
        e_path, e_yaw, e_x = tracking_errors(veh, x, rp)
        a = carry.acc
        live = ((~carry.failed) & (~frozen)).astype(float)
        acc = Accumulators(
            effort=a.effort + live * C.dot(C.comps(f), C.comps(f)) * h,
            effort_input=a.effort_input + live * f * f * h,
            work=a.work + live * jnp.abs(C.dot(C.comps(f), C.mv(veh.B_r.T, C.comps(x[:n])))) * h,
            path_sum=a.path_sum + live * e_path,
            path_max=jnp.maximum(a.path_max, live * e_path),
            yaw_sum=a.yaw_sum + live * e_yaw,
            yaw_max=jnp.maximum(a.yaw_max, live * e_yaw),
            x_sum=a.x_sum + live * e_x,
        )
        new = Carry(x_next, P_next, u, acc, failed, jnp.where(newly, k + 1, carry.fail_step))
        rec = None
        if record:
            rec = dict(x=x, eta_d=rp.eta, nu_d=rp.nu, f=f, f1=u.f1, f2=u.f2, f3=u.f3, sigma=u.sigma, P=u.P)
        return new, rec

    z = jnp.asarray(0.0)
    acc0 = Accumulators(z, jnp.zeros(m), z, z, z, z, z, z)
    u0 = ControlOut(jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.zeros(n), jnp.zeros(2 * n))
    carry0 = Carry(x0, jnp.zeros(2 * n), u0, acc0, jnp.asarray(False), jnp.asarray(-1))
    # With records, the loop runs record_every "frozen" steps past the end (state, costate and metrics
    # held): the first of them records the final instant, so the control law is compiled only once.
    steps = jnp.arange(n_steps + extra)
    if record and record_every > 1:
        if n_steps % record_every:
            raise ValueError("n_steps must be a multiple of record_every")

        def outer(c, ks):
            c, recs = jax.lax.scan(step, c, ks)
            return c, jax.tree_util.tree_map(lambda r: r[0], recs)

        carry, records = jax.lax.scan(outer, carry0, steps.reshape(-1, record_every))
    else:
        carry, records = jax.lax.scan(step, carry0, steps)

    # final instant: errors for the trapezoidal averages and the last record
    rpN, rp0 = rp_at(n_steps), rp_at(0)
    eN = tracking_errors(veh, carry.x, rpN)
    e0 = tracking_errors(veh, x0, rp0)
    a = carry.acc
    N = float(n_steps)
    nan = jnp.nan
    bad = carry.failed
    trap = lambda s, i: jnp.where(bad, nan, (s - 0.5 * e0[i] + 0.5 * eN[i]) / N)  # noqa: E731
    metrics = dict(
        effort=jnp.where(bad, nan, a.effort),
        effort_input=jnp.where(bad, nan, a.effort_input),
        mechanical_work_J=jnp.where(bad, nan, a.work),
        path_error_max_mm=jnp.where(bad, nan, 1e3 * jnp.maximum(a.path_max, eN[0])),
        path_error_avg_mm=1e3 * trap(a.path_sum, 0),
        yaw_error_max_deg=jnp.where(bad, nan, jnp.degrees(jnp.maximum(a.yaw_max, eN[1]))),
        yaw_error_avg_deg=jnp.degrees(trap(a.yaw_sum, 1)),
        x_error_avg_mm=1e3 * trap(a.x_sum, 2),
    )
    return Outcome(carry.x, metrics, carry.failed, carry.fail_step, records if record else None)


def divergence_message(veh: Vehicle, x, t: float) -> str:
    """Name the time, the state and the likely cause of a run that left the model's validity."""
    n = veh.n_free
    x = np.asarray(x)
    nu, eta = np.asarray(veh.expand(jnp.asarray(x[:n]))), np.asarray(veh.expand(jnp.asarray(x[n:])))
    if not np.all(np.isfinite(x)):
        cause = "the state became non-finite (the controller or the plant blew up)"
    else:
        cause = f"|theta| reached {THETA_LIMIT_DEG:g} deg, where J(eta) is singular"
    state = ", ".join(f"{k}={v:.3g}" for k, v in zip(("u", "v", "w", "p", "q", "r"), nu))
    pose = ", ".join(
        f"{k}={v:.3g}" for k, v in zip(("x", "y", "z", "phi", "theta", "psi"), [*eta[:3], *np.degrees(eta[3:])])
    )
    return (
        f"simulation diverged at t = {t:.2f} s: {cause}; last valid state {state}; pose {pose} (angles in deg). "
        "Try a smaller dt, smaller gains (delta, lambda) or a milder uncertainty"
    )


def check_multiple(value: float, dt: float, name: str) -> None:
    for v, nm in ((value, name), (dt, "dt")):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"'{nm}' must be a finite number > 0 (got {v:g})")
    k = value / dt
    if not math.isfinite(k) or k > 1e9:
        raise ConfigError(f"'{name}' = {value:g} is {k:.3g} steps of dt = {dt:g}; use a larger dt or a shorter run")
    if abs(k - round(k)) > 1e-6 * max(1.0, k) or round(k) < 1:
        raise ConfigError(f"'{name}' = {value:g} must be a whole multiple of dt = {dt:g}")


