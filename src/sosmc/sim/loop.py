"""The one closed loop: plant, reference and any controller of :mod:`sosmc.control`, compiled once (docs/numerics.md).

The whole run is one ``jax.lax.scan`` of fixed steps. Each step evaluates the controller
through its protocol (:mod:`sosmc.control.protocol`) at the start of the step and holds the
force over it (zero-order hold), integrates the plant and the controller's own continuous
state together with RK4, applies the controller's discrete update, and accumulates the docs/metrics.md
metrics in the carry. A run is a pure function of its inputs and batches with ``vmap``
(:mod:`sosmc.sim.batch`). The loop knows no controller by name.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple

import jax
import numpy as np

from .._jax import jnp
from ..control.protocol import Context, Controller, Output
from ..errors import ConfigError
from ..model.integrators import ODE5_C, ode5, rk4
from ..model.ops import dot, matvec
from ..model.plant import Uncertainty, nominal_derivative, plant_derivative
from ..model.reference import RefPoint, Reference, reference_point
from ..model.vehicle import Vehicle
from ..model.thrusters import delivered_force, endurance_hours, power, thrust_rate
from . import conditions as env_
from .conditions import Conditions
from .feedforward import NUMERICS, Derivatives, Numerics, derivative_point, store
from .metrics import tracking_errors
from .zeros import Specialised

THETA_LIMIT_DEG = 89.0


class Accumulators(NamedTuple):
    """Running sums of the metrics (docs/metrics.md), updated inside the loop (memory independent of run length)."""

    effort: jax.Array        # sum f'f h                 (Eq. 27 integrand)
    effort_input: jax.Array  # per input: sum f_i^2 h
    work: jax.Array          # sum |f' B' nu| h (mechanical work)
    path_sum: jax.Array
    path_max: jax.Array
    yaw_sum: jax.Array
    yaw_max: jax.Array
    x_sum: jax.Array
    effort_late: jax.Array   # sum f'f h over the samples with t >= effort_cut (the saving after the start-up)
    effort_peak: jax.Array   # the largest single sample f'f h
    energy: Any = ()         # conditions with thrusters: the thrusters' electrical energy (J)
    saturated: Any = ()      # conditions with thrusters: the time (s) the demand exceeded the thrust limits


class Carry(NamedTuple):
    x: jax.Array
    state: Any          # the controller's own state (its protocol's init)
    u: Output
    acc: Accumulators
    failed: jax.Array
    fail_step: jax.Array
    blocks: Any         # the Derivative blocks' stored samples (feed-forward "derivative"), else ()
    env: Any = ()       # the conditions' state (sim.conditions.EnvState), else ()


class Outcome(NamedTuple):
    """What one closed-loop run returns (arrays; batched runs add a leading axis)."""

    x_final: jax.Array
    metrics: dict
    failed: jax.Array
    fail_step: jax.Array
    records: dict | None


def _valid(veh: Vehicle, x):
    ok = jnp.all(jnp.isfinite(x))
    if 4 in veh.free:
        theta = x[veh.n_free + veh.free.index(4)]
        ok = ok & (jnp.abs(theta) < np.radians(THETA_LIMIT_DEG))
    return ok


def controller_has_rate(veh: Vehicle, ctrl: Controller, x0) -> bool:
    """Whether the controller has a continuous state to integrate beside the plant: its ``has_rate``, else
    ``rate`` traced abstractly, once per controller type and shapes (SOSMC's costate rate takes 0.3 s to trace)."""
    known = getattr(ctrl, "has_rate", None)
    return bool(known) if known is not None else rate_probe(veh, ctrl, x0)


def rate_probe(veh: Vehicle, ctrl: Controller, x0) -> bool:
    """Whether ``ctrl.rate`` returns a derivative (not None), found by tracing it abstractly."""
    return _rate_probe.eval_shape(veh, ctrl, x0) is not None


@jax.jit
def _rate_probe(veh: Vehicle, ctrl: Controller, x):
    return ctrl.rate(veh, x, ctrl.init(veh, x), x)


def zoh_step(rhs, ctrl: Controller, veh: Vehicle, x, state, f, t, h, x_d=None, components: bool = False):
    """One RK4 step of the plant x' = rhs(t, x, f) with f held, and of the controller's state beside it.

    ``x_d``: the reference x_d at t, t + h/2, t + h, needed when the controller has a rate; ``components``: as
    :func:`~sosmc.model.integrators.rk4`'s.
    """
    if x_d is None:
        return rk4(lambda y, tt: rhs(tt, y, f), x, h, (t, t + 0.5 * h, t + h), components), state

    def aug(z, args):
        (xx, ss), (tt, xdd) = z, args
        return rhs(tt, xx, f), ctrl.rate(veh, xx, ss, xdd)

    return rk4(aug, (x, state), h, tuple(zip((t, t + 0.5 * h, t + h), x_d)), components)


def predict(veh: Vehicle, ctrl: Controller, x, steps: int, h: float, ahead):
    """The loop's own step on the nominal model under ``ctrl`` (no continuous controller state) from x over
    ``steps`` steps of ``h``; ``ahead(j)`` is the reference at step j. Returns the states at the ``steps + 1``
    nodes and x_d there (the receding costate's prediction, :class:`~sosmc.control.protocol.Context`)."""
    rhs = lambda tt, y, f: nominal_derivative(veh, y, f)  # noqa: E731

    def forward(y, j):
        rp = ahead(j)
        u = ctrl.output(veh, Context(j, None, rp), y, ctrl.init(veh, y))
        y_next, _ = zoh_step(rhs, ctrl, veh, y, (), u.f, jnp.asarray(0.0), h)
        return y_next, (y, rp.x)

    y_end, (ys, xds) = jax.lax.scan(forward, x, jnp.arange(steps))
    return jnp.concatenate([ys, y_end[None]], axis=0), jnp.concatenate([xds, ahead(steps).x[None]], axis=0)


def control_instant(veh: Vehicle, ctrl: Controller, ctx: Context, x, state, held: Output, k, control_every: int):
    """The output at step k and the controller's state: at a control instant (every ``control_every`` steps)
    its optional ``plan`` (e.g. a receding-horizon solve) updates the state, then ``output`` gives the force;
    between instants the last output is held and the state kept."""
    planner = getattr(ctrl, "plan", None)

    def fresh():
        s = planner(veh, ctx, x, state) if planner is not None else state
        return ctrl.output(veh, ctx, x, s), s

    if control_every == 1:
        return fresh()
    return jax.lax.cond(k % control_every == 0, fresh, lambda: (held, state))


def lookahead_grid(ctrl: Controller, dt: float) -> tuple[int, float, int]:
    """(steps, spacing, stride) of the controller's lookahead: a lookahead on the step grid (spacing a whole
    ``stride`` of steps) is read from the reference table, extended by it; stride 0: evaluated in the step."""
    if ctrl.lookahead is None:
        return 0, 0.0, 0
    look_steps, look_h = ctrl.lookahead
    r = look_h / dt
    return look_steps, look_h, int(round(r)) if abs(r - round(r)) < 1e-9 and round(r) >= 1 else 0


@jax.tree_util.register_pytree_node_class
class ReferenceTable:
    """The reference at t = i * ``spacing``, i = 0 .. rows - 1: ``points``, a RefPoint of arrays, rows first; and
    ``mid``, None or x_d = [nu_d; eta_d] at the midpoints t = (2i + 1) * (spacing / 2), i = 0 .. rows - 2 (what a
    controller state's RK4 stages read between the steps: the rest of the reference is not computed there)."""

    def __init__(self, points: RefPoint, spacing: float, mid=None):
        self.points, self.spacing, self.mid = points, spacing, mid

    @property
    def rows(self) -> int:
        return int(np.shape(self.points.eta)[0])

    def tree_flatten(self):
        return (self.points, self.mid), self.spacing

    @classmethod
    def tree_unflatten(cls, spacing, children):
        return cls(children[0], spacing, children[1])


def tabulate(veh: Vehicle, ref: Reference, rows: int, spacing: float, midpoints: bool = False) -> ReferenceTable:
    """The reference at t = i * spacing, i = 0 .. rows - 1, and with ``midpoints`` x_d at t = (2i + 1) (spacing / 2),
    i = 0 .. rows - 2 (each one vectorised evaluation over its grid)."""
    points = jax.vmap(lambda tt: reference_point(veh, ref, tt))(jnp.arange(rows) * spacing)
    mid = None
    if midpoints:  # x_d alone: its tangent's second derivative (nu_d') is not computed
        mid = jax.vmap(lambda tt: reference_point(veh, ref, tt).x)(jnp.arange(1, 2 * rows - 1, 2) * (0.5 * spacing))
    return ReferenceTable(points, spacing, mid)


def table_rows(ctrl: Controller, dt: float, n_steps: int, record_every: int = 1, record: bool = True) -> int:
    """The rows of the table a held-control :func:`closed_loop` with these arguments reads: the reference at its
    steps, the frozen steps after the end where it records and the controller's lookahead past the last step."""
    look_steps, _, stride = lookahead_grid(ctrl, dt)
    return n_steps + (record_every if record else 0) + look_steps * stride + 1


FLOAT = 8  # bytes of a float64
TABLE_MARGIN = 1.8  # XLA's temporaries while it tabulates the reference (measured 520 B/step for 320 B of table)


def table_bytes(n_free: int, rows: int, midpoints: bool = False) -> float:
    """Peak bytes of tabulating ``rows`` rows of the reference (4 n floats a row, 2 n more with x_d at the
    ``midpoints``, and XLA's temporaries)."""
    return rows * (6 if midpoints else 4) * n_free * FLOAT * TABLE_MARGIN


def _grid_of(ctrl: Controller, dt: float, n_steps: int, record_every: int, record: bool, has_rate: bool):
    """(rows, spacing, midpoints) of the table a held-control :func:`closed_loop` with these arguments reads
    (:func:`table_rows`; and, where the controller's state is integrated by RK4 beside the plant, x_d at the half
    steps between)."""
    return table_rows(ctrl, dt, n_steps, record_every, record), dt, has_rate


def reference_table(veh: Vehicle, ref: Reference, ctrl: Controller, x0, *, dt: float, n_steps: int,
                    record_every: int = 1, record: bool = True, numerics: str | Numerics = "exact"):
    """The :class:`ReferenceTable` that :func:`closed_loop` reads with these arguments (its ``table``), or None where
    it reads none (a controller evaluated at every stage); made once, it serves every loop of this vehicle,
    reference and controller."""
    if not numerics_of(numerics).hold:
        return None
    return _tabulated(veh, ref, *_grid_of(ctrl, dt, n_steps, record_every, record, controller_has_rate(veh, ctrl, x0)))


_tabulated = jax.jit(tabulate, static_argnums=(2, 3, 4))


def context_at(veh: Vehicle, ref: Reference, ctrl: Controller, t, k=0) -> Context:
    """The loop's :class:`~sosmc.control.protocol.Context` at time t with the exact reference (to call a controller
    outside the loop, e.g. ``ctrl.output(veh, context_at(veh, ref, ctrl, t), x, state)``)."""
    look_h = ctrl.lookahead[1] if ctrl.lookahead is not None else 0.0
    t = jnp.asarray(t, dtype=float)
    return Context(k, t, reference_point(veh, ref, t), lambda j: reference_point(veh, ref, t + j * look_h),
                   partial(predict, veh))


def numerics_of(numerics) -> Numerics:
    """A :class:`~sosmc.sim.feedforward.Numerics` from its name (``exact`` | ``authors``) or itself."""
    if isinstance(numerics, Numerics):
        return numerics
    if numerics not in NUMERICS:
        raise ConfigError(f"unknown numerics '{numerics}'; choose one of {', '.join(NUMERICS)}")
    return NUMERICS[numerics]


@partial(Specialised, static_argnames=("dt", "n_steps", "record_every", "control_every", "precompute_reference",
                                       "record", "numerics", "effort_cut", "stage_components"), skip=(4, "x0"))
def closed_loop(veh: Vehicle, unc: Uncertainty, ref: Reference, ctrl: Controller, x0, *, dt: float, n_steps: int,
                record_every: int = 1, control_every: int = 1, precompute_reference: bool = True,
                record: bool = True, numerics: str | Numerics = "exact", effort_cut: float = 1.0,
                conditions: Conditions | None = None, table: ReferenceTable | None = None,
                stage_components: bool = False) -> Outcome:
    """Simulate one closed loop for ``n_steps`` fixed steps of ``dt`` from ``x0`` (free-DOF state).

    ``ctrl``: any controller of the protocol, prepared (:func:`sosmc.control.prepare`).
    ``numerics``: ``exact`` (docs/numerics.md: RK4, the control computed every ``control_every`` steps
    and held, exact feed-forward; effort = sum over steps of f'f h) or ``authors`` (docs/numerics.md:
    ode5 with the controller at every stage and the feed-forward from emulated Simulink
    Derivative blocks; forces logged at the N + 1 major steps, effort = h sum over them).
    With ``record`` the pre-step state, reference, forces, costate and the cumulative effort
    are returned every ``record_every`` steps (plus the final instant); the metrics are always
    accumulated in the loop (``effort_late``: the effort of the samples with t >= ``effort_cut``).
    ``conditions``: thrusters, current and sensors (:mod:`sosmc.sim.conditions`, docs/realism.md; held
    control only); ``None`` is the paper's ideal loop, unchanged. ``table``: the reference tabulated once for
    many loops (:func:`reference_table`); None tabulates it here. ``stage_components``: the RK4 stages carry the
    state component by component (:func:`~sosmc.model.integrators.rk4`), the same arithmetic: faster under
    ``vmap`` (:mod:`sosmc.sim.batch` sets it), slower in a single run.
    """
    num = numerics_of(numerics)
    if num.integrator not in ("rk4", "ode5"):
        raise ConfigError(f"unknown integrator '{num.integrator}'; choose rk4 or ode5")
    if num.hold and (num.integrator != "rk4" or num.feedforward != "exact"):
        raise ConfigError("a held control (hold = true) runs with rk4 and the exact feed-forward only")
    if not num.hold and control_every != 1:
        raise ConfigError("a controller evaluated at every stage has no control_dt; use control_every = 1")
    if not num.hold and getattr(ctrl, "plan", None) is not None:
        raise ConfigError("a controller that plans (e.g. NMPC) runs with a held control: numerics 'exact'")
    planned_dt = getattr(ctrl, "control_dt", None)  # a planner's own interval (NMPC: its warm start's shift)
    if planned_dt is not None and abs(control_every * dt - planned_dt) > 1e-9 * planned_dt:
        ratio = planned_dt / dt
        fix = (f"use control_every = {round(ratio)}" if abs(ratio - round(ratio)) < 1e-9 * ratio and round(ratio) >= 1
               else f"use a dt that divides {planned_dt:g} s")
        raise ConfigError(f"the controller plans for a control interval of {planned_dt:g} s but the loop holds "
                          f"control_every * dt = {control_every * dt:g} s; {fix}")
    cond = conditions
    if cond is not None and not num.hold:
        raise ConfigError("thrusters, a current or sensors run with numerics 'exact' (a held control) only")
    if cond is not None and (cond.actuation not in env_.ACTUATION or (cond.actuation == "thrusters"
                                                                       and cond.thrusters is None)):
        raise ConfigError(f"conditions: actuation '{cond.actuation}' needs one of {', '.join(env_.ACTUATION)}, "
                          "and 'thrusters' a thruster layout (Conditions(thrusters=...))")
    n = veh.n_free
    m = veh.B.shape[1]
    h = dt
    state0 = ctrl.init(veh, x0)
    has_rate = controller_has_rate(veh, ctrl, x0)
    extra = record_every if record else 0  # frozen steps after the end (see the scan below)
    if not num.hold:
        extra = max(extra, 1)  # the final sample t = N h is logged (and counted in the effort) too
    blocks0 = Derivatives.empty(n) if num.feedforward == "derivative" else ()
    # a lookahead grid t + j h_a on the step grid (h_a / dt whole) is read from the table, extended by it
    look_steps, look_h, stride = lookahead_grid(ctrl, dt)
    # the every-stage numerics evaluate their feed-forward in the step; only a held control reads a table
    precompute_reference = precompute_reference and num.hold
    if precompute_reference:
        grid = _grid_of(ctrl, dt, n_steps, record_every, record, has_rate)
        if table is None:
            table = tabulate(veh, ref, *grid)
        elif (table.rows, table.spacing, table.mid is not None) != grid:
            said = lambda rows, spacing, mid: (f"{rows} rows {spacing:g} s apart"  # noqa: E731
                                               + (" and x_d at the half steps" if mid else ""))
            raise ConfigError(f"the reference table has {said(table.rows, table.spacing, table.mid is not None)}; this "
                              f"loop reads {said(*grid)} (make it with reference_table and this loop's arguments)")
        points = table.points
        rp_at = lambda i: jax.tree_util.tree_map(lambda a: a[i], points)  # noqa: E731
    else:
        rp_at = lambda i: reference_point(veh, ref, i * h)  # noqa: E731
    # x_d at t + h/2 and t + h for the controller state's RK4 at step k (t = k h = (2k) (h/2) exactly)
    if precompute_reference and has_rate:
        xd_stages = lambda k, rp: (rp.x, table.mid[k], rp_at(k + 1).x)  # noqa: E731
    else:
        xd_stages = lambda k, rp: (rp.x, *(reference_point(veh, ref, j * (0.5 * h)).x  # noqa: E731
                                           for j in (2 * k + 1, 2 * k + 2)))

    def context(k, current=None):
        t = k * h
        if stride and precompute_reference:
            ahead = lambda j: rp_at(k + j * stride)  # noqa: E731
        else:
            ahead = lambda j: reference_point(veh, ref, t + j * look_h)  # noqa: E731
        return Context(k, t, rp_at(k), ahead, partial(predict, veh), current)

    rhs = lambda tt, y, f: plant_derivative(veh, unc, tt, y, f)  # noqa: E731

    def realistic(carry: Carry, k):
        """A held control under the conditions (docs/realism.md): the controller sees the measurement, the plant
        the current and, with thrusters, the force they deliver; RK4 on plant, controller state, thrusts, energy."""
        x, s, env = carry.x, carry.state, carry.env
        meas, meas_next = env_.measure(cond, env, x, k)
        v_c = env_.current_now(cond, env)
        ctx = context(k, v_c if cond.current is not None and cond.current.known else None)
        rp, t = ctx.rp, ctx.t
        u, s = control_instant(veh, ctrl, ctx, meas, s, carry.u, k, control_every)
        thr, lagged, sensed = cond.thrusters, cond.lagged, cond.sensors is not None
        demand, saturated = env_.thrust_demand(veh, thr, u.f, lagged) if thr is not None else ((), ())

        def rates(z, args):
            (xx, ss, uu, _), (tt, xdd) = z, args
            tau = delivered_force(thr, uu) if lagged else None
            return (plant_derivative(veh, unc, tt, xx, u.f, v_c=v_c, tau=tau),
                    ctrl.rate(veh, meas if sensed else xx, ss, xdd) if has_rate else ss,
                    thrust_rate(thr, uu, demand) if lagged else (),
                    jnp.sum(power(thr, uu)) if lagged else ())

        x_d = xd_stages(k, rp) if has_rate else ((), (), ())
        z0 = (x, s, env.thrust, jnp.asarray(0.0) if lagged else ())
        x_next, s_next, u_next, energy = rk4(rates, z0, h, tuple(zip((t, t + 0.5 * h, t + h), x_d)),
                                             stage_components)
        if lagged:
            u_next = jnp.clip(u_next, -thr.reverse, thr.forward)  # RK4 may overshoot a limit by rounding
        elif thr is not None:
            energy = jnp.sum(power(thr, demand)) * h  # the unlimited demand, held over the step
        env_next = env_.EnvState(meas_next, u_next, env_.next_deviation(cond, env, k, h))
        side = dict(thrust=env.thrust if lagged else demand, energy=energy, saturated=saturated, v_c=v_c, meas=meas)
        return rp, u, x_next, s_next, carry.blocks, env_next, side

    def held(carry: Carry, k):
        """docs/numerics.md: the control at the start of the step, held over it; RK4 on the plant and controller state."""
        x, s = carry.x, carry.state
        ctx = context(k)
        rp, t = ctx.rp, ctx.t
        u, s = control_instant(veh, ctrl, ctx, x, s, carry.u, k, control_every)
        x_d = xd_stages(k, rp) if has_rate else None
        x_next, s_next = zoh_step(rhs, ctrl, veh, x, s, u.f, t, h, x_d, stage_components)
        return rp, u, x_next, s_next, carry.blocks

    def every_stage(carry: Carry, k):
        """docs/numerics.md: the controller evaluated at every stage of the step, feed-forward from the chosen source."""
        x, s = carry.x, carry.state
        t = k * h
        if num.feedforward == "derivative":
            point = lambda tt, blocks: derivative_point(veh, ref, blocks, tt)  # noqa: E731
        else:
            point = lambda tt, blocks: reference_point(veh, ref, tt)  # noqa: E731
        rp = point(t, carry.blocks)
        blocks = store(carry.blocks, t, rp) if num.feedforward == "derivative" else carry.blocks

        def ctx_at(tt, rpi):
            ahead = lambda j: reference_point(veh, ref, tt + j * look_h)  # noqa: E731
            return Context(k, tt, rpi, ahead, partial(predict, veh))

        u = ctrl.output(veh, ctx_at(t, rp), x, s)  # the major step's output: the logged sample

        def stage(z, c):
            (xx, ss), tt = z, t + c * h
            rpi = point(tt, blocks)
            ui = ctrl.output(veh, ctx_at(tt, rpi), xx, ss)
            return rhs(tt, xx, ui.f), (ctrl.rate(veh, xx, ss, rpi.x) if has_rate else ss)

        if num.integrator == "ode5":
            x_next, s_next = ode5(stage, (x, s), h, ODE5_C)
        else:
            x_next, s_next = rk4(stage, (x, s), h, (jnp.asarray(0.0), jnp.asarray(0.5), jnp.asarray(1.0)),
                                 stage_components)
        return rp, u, x_next, s_next, blocks

    def step(carry: Carry, k):
        x, s = carry.x, carry.state
        if cond is None:
            rp, u, x_next, s_next, blocks = (held if num.hold else every_stage)(carry, k)
            env_next, side = (), {}
        else:
            rp, u, x_next, s_next, blocks, env_next, side = realistic(carry, k)
        f = u.f
        s_next = ctrl.update(veh, s_next, k + 1, h)
        frozen = k >= n_steps  # the extra steps after the end only record the final instant
        ok = _valid(veh, x_next) | frozen
        newly = (~carry.failed) & (~ok)
        failed = carry.failed | (~ok)
        hold = failed | frozen
        x_next = jnp.where(hold, x, x_next)
        s_next = jax.tree_util.tree_map(lambda a, b: jnp.where(hold, a, b), s, s_next)
        blocks = jax.tree_util.tree_map(lambda a, b: jnp.where(hold, a, b), carry.blocks, blocks)
        env_next = jax.tree_util.tree_map(lambda a, b: jnp.where(hold, a, b), carry.env, env_next)
        e_path, e_yaw, e_x = tracking_errors(veh, x, rp)
        a = carry.acc
        live = ((~carry.failed) & (~frozen)).astype(float)
        # a held force counts over its step; logged samples (every stage) count at t = 0, h, ..., N h
        sampled = live if num.hold else ((~carry.failed) & (k <= n_steps)).astype(float)
        ff = dot(f, f) * h
        if cond is not None and cond.lagged:  # the work of the force the thrusters deliver
            tau = delivered_force(cond.thrusters, side["thrust"])
            power_mech = jnp.abs(sum(tau[d] * x[i] for i, d in enumerate(veh.free)))
        else:
            power_mech = jnp.abs(dot(f, matvec(veh.B_r.T, x[:n])))
        metered = cond is not None and cond.thrusters is not None
        acc = Accumulators(
            effort=a.effort + sampled * ff,
            effort_input=a.effort_input + sampled * f * f * h,
            work=a.work + live * power_mech * h,
            path_sum=a.path_sum + live * e_path,
            path_max=jnp.maximum(a.path_max, live * e_path),
            yaw_sum=a.yaw_sum + live * e_yaw,
            yaw_max=jnp.maximum(a.yaw_max, live * e_yaw),
            x_sum=a.x_sum + live * e_x,
            effort_late=a.effort_late + sampled * (k * h >= effort_cut - 1e-9 * h) * ff,
            effort_peak=jnp.maximum(a.effort_peak, sampled * ff),
            energy=a.energy + live * side["energy"] if metered else (),
            saturated=a.saturated + live * side["saturated"] * h if metered else (),
        )
        new = Carry(x_next, s_next, u, acc, failed, jnp.where(newly, k + 1, carry.fail_step), blocks, env_next)
        rec = None
        if record:
            rec = dict(x=x, eta_d=rp.eta, nu_d=rp.nu, f=f, f1=u.f1, f2=u.f2, f3=u.f3, sigma=u.sigma, P=u.P,
                       effort_cum=a.effort)
            if metered:
                rec.update(thrust=side["thrust"], power=power(cond.thrusters, side["thrust"]))
            if cond is not None and cond.current is not None:
                rec.update(current=side["v_c"])
            if cond is not None and cond.sensors is not None:
                rec.update(measured=side["meas"])
        return new, rec

    z = jnp.asarray(0.0)
    metered = cond is not None and cond.thrusters is not None
    acc0 = Accumulators(z, jnp.zeros(m), z, z, z, z, z, z, z, z, z if metered else (), z if metered else ())
    u0 = Output(jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.zeros(m), jnp.zeros(n), jnp.zeros(2 * n))
    carry0 = Carry(x0, state0, u0, acc0, jnp.asarray(False), jnp.asarray(-1), blocks0, env_.initial_state(cond, x0))
    # With records, the loop runs record_every "frozen" steps past the end (state, controller state and
    # metrics held): the first of them records the final instant, so the control law is compiled only once.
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
    eN = tracking_errors(veh, carry.x, rp_at(n_steps))
    e0 = tracking_errors(veh, x0, rp_at(0))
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
        effort_late=jnp.where(bad, nan, a.effort_late),
        effort_peak=jnp.where(bad, nan, a.effort_peak),
    )
    if metered:
        thr = cond.thrusters
        duration = N * h
        total = a.energy + thr.hotel * duration  # J
        metrics.update(
            thruster_energy_Wh=jnp.where(bad, nan, a.energy / 3600.0),
            energy_Wh=jnp.where(bad, nan, total / 3600.0),
            endurance_h=jnp.where(bad, nan, endurance_hours(thr, total / 3600.0, duration)),
            saturated_share=jnp.where(bad, nan, a.saturated / duration),
        )
    return Outcome(carry.x, metrics, carry.failed, carry.fail_step, records if record else None)


def divergence_message(veh: Vehicle, x, t: float, dt: float | None = None) -> str:
    """Name the step, the last valid state and the likely causes of a run that left the model's validity.

    ``x`` is the state the loop kept: the last *valid* one, at the start of the failing step that ends at
    ``t``. The failing state itself is not kept, so the cause is not read from ``x`` (a valid state is
    finite and has |theta| < 89 deg: reading it gave "|theta| reached 89 deg" beside a pose of zeros).
    """
    n = veh.n_free
    x = np.asarray(x)
    nu, eta = np.asarray(veh.expand(jnp.asarray(x[:n]))), np.asarray(veh.expand(jnp.asarray(x[n:])))
    state = ", ".join(f"{k}={v:.3g}" for k, v in zip(("u", "v", "w", "p", "q", "r"), nu))
    pose = ", ".join(
        f"{k}={v:.3g}" for k, v in zip(("x", "y", "z", "phi", "theta", "psi"), [*eta[:3], *np.degrees(eta[3:])])
    )
    start = t - dt if dt is not None else None
    where = f"in the step from t = {start:.4g} s to t = {t:.4g} s" if dt is not None else f"at t = {t:.2f} s"
    first = dt is not None and start <= 0.5 * dt
    return (
        f"simulation diverged {where}: the state became non-finite or |theta| reached {THETA_LIMIT_DEG:g} deg "
        f"(where J(eta) is singular); {'the initial' if first else 'last valid'} state"
        f"{'' if start is None else f' (t = {start:.4g} s)'} {state}; pose {pose} (angles in deg). "
        "Try a smaller dt, smaller gains (delta, lambda) or a milder uncertainty"
    )


MIN_STEPS = 2
MAX_STEPS = 1e9  # the most steps a run may have (more is a mistake of units, and days of computing)


def check_steps(t_final: float, dt: float, name: str = "t_final", step_name: str = "dt") -> None:
    """A run needs at least MIN_STEPS steps: dt = t_final is one RK4 step across the whole manoeuvre (``name``,
    ``step_name``: what the caller calls them, a field or an option)."""
    n = int(round(t_final / dt))
    if n < MIN_STEPS:
        raise ConfigError(f"'{step_name}' = {dt:g} s leaves {n} step in '{name}' = {t_final:g} s; a run needs at "
                          f"least {MIN_STEPS} steps ({step_name} <= {name} / {MIN_STEPS}; the scenarios use dt = 0.01 "
                          "s)")


def check_multiple(value: float, dt: float, name: str, step_name: str = "dt") -> None:
    """``value`` (named ``name``) must be a whole multiple of the step ``dt`` (named ``step_name``)."""
    for v, nm in ((value, name), (dt, step_name)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"'{nm}' must be a finite number > 0 (got {v:g})")
    k = value / dt
    if not math.isfinite(k) or k > MAX_STEPS:
        raise ConfigError(f"'{name}' = {value:g} is {k:.3g} steps of {step_name} = {dt:g}, more than the "
                          f"{MAX_STEPS:.0e} a run may have; use a smaller '{name}' or a larger {step_name}")
    if abs(k - round(k)) > 1e-6 * max(1.0, k) or round(k) < 1:
        raise ConfigError(f"'{name}' = {value:g} must be a whole multiple of {step_name} = {dt:g}")


def check_period(period: float, t_final: float, name: str) -> None:
    """A sample period ``period`` (named ``name``: a held control's, the sensors') must fit in the run: a longer
    one samples once, at t = 0, and holds that sample to the end."""
    if period > t_final * (1.0 + 1e-12):
        raise ConfigError(f"'{name}' = {period:g} s is longer than the run ('t_final' = {t_final:g} s), so it would "
                          f"sample only once, at t = 0; use a '{name}' <= t_final")
