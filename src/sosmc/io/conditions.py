"""A scenario's realism tables: ``actuation``, ``[current]`` and ``[sensors]`` (docs/realism.md), validated.

The specs keep the values as a user writes them (degrees, seeds) so a scenario writes back unchanged;
:meth:`CurrentSpec.build` and :meth:`SensorSpec.build` make the loop's pytrees.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .._jax import jnp
from ..errors import ConfigError
from ..model.current import Current
from ..sim.conditions import ACTUATION, Conditions, Sensors, stream_key
from ..sim.loop import check_multiple
from .toml import Table, check_seed


@dataclasses.dataclass(frozen=True)
class CurrentSpec:
    """``[current]``: constant NED ``velocity`` (m/s) plus Gauss-Markov speed (``speed_sigma`` m/s, ``speed_tau`` s)
    and direction (``direction_sigma_deg``, ``direction_tau`` s) deviations; ``known``; ``seed``."""

    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    speed_sigma: float = 0.0
    speed_tau: float = 300.0
    direction_sigma_deg: float = 0.0
    direction_tau: float = 300.0
    known: bool = False
    seed: int = 0

    def build(self, seed: int | None = None, key=None) -> Current:
        """The loop's :class:`~sosmc.model.current.Current`; its random walk from ``key``, else from the stream 1 of
        ``seed`` (or its own), apart from the noise's and from a random plant's draws with the same seed."""
        if key is None:
            key = stream_key(self.seed if seed is None else seed, 1)
        a = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        return Current(a(self.velocity), a(self.speed_tau), a(self.speed_sigma), a(self.direction_tau),
                       a(np.radians(self.direction_sigma_deg)), key, self.known)

    def to_dict(self) -> dict:
        return {"velocity": list(self.velocity), "speed_sigma": self.speed_sigma, "speed_tau": self.speed_tau,
                "direction_sigma_deg": self.direction_sigma_deg, "direction_tau": self.direction_tau,
                "known": self.known, "seed": self.seed}


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """``[sensors]``: sample period ``dt`` (s) and the noise standard deviations ``velocity_sigma`` (u v w in m/s,
    p q r in deg/s) and ``pose_sigma`` (x y z in m, phi theta psi in deg); ``seed``."""

    dt: float = 0.1  # s (the TOML's default is the run's dt; this is the study's 10 Hz)
    velocity_sigma: tuple[float, ...] = (0.0,) * 6
    pose_sigma: tuple[float, ...] = (0.0,) * 6
    seed: int = 0

    def sigma(self, veh) -> np.ndarray:
        """The standard deviations of the free-DOF state [nu; eta] in SI units (rad, rad/s)."""
        vel = np.array(self.velocity_sigma, dtype=float)
        pose = np.array(self.pose_sigma, dtype=float)
        vel[3:], pose[3:] = np.radians(vel[3:]), np.radians(pose[3:])
        free = list(veh.free)
        return np.concatenate([vel[free], pose[free]])

    def build(self, veh, dt: float, seed: int | None = None, key=None) -> Sensors:
        """The loop's :class:`~sosmc.sim.conditions.Sensors` for a run of step ``dt``."""
        check_multiple(self.dt, dt, "sensors.dt")
        if key is None:  # the stream 2, as the current's is 1 (sim.batch.keyed tags a study's keys alike)
            key = stream_key(self.seed if seed is None else seed, 2)
        return Sensors(jnp.asarray(self.sigma(veh)), key, int(round(self.dt / dt)))

    def to_dict(self) -> dict:
        return {"dt": self.dt, "velocity_sigma": list(self.velocity_sigma), "pose_sigma": list(self.pose_sigma),
                "seed": self.seed}


def _list(values) -> str:
    """A vector as a user writes it in TOML: [10, 0, 0.5]."""
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"


def current_from_table(t: Table) -> CurrentSpec:
    w = t._name
    velocity = tuple(t.vector("velocity", 3, [0.0, 0.0, 0.0]))
    speed_sigma = t.number("speed_sigma", 0.0, nonnegative=True)
    speed_tau = t.number("speed_tau", 300.0, positive=True)
    direction_sigma = t.number("direction_sigma_deg", 0.0, nonnegative=True)
    direction_tau = t.number("direction_tau", 300.0, positive=True)
    known = t.raw("known", False)
    if not isinstance(known, bool):
        raise ConfigError(f"'{w('known')}' must be true or false (got {known!r})")
    seed = check_seed(t.raw("seed", 0), w("seed"))
    t.finish()
    if float(np.max(np.abs(velocity))) > 5.0 or float(np.linalg.norm(velocity)) + 3 * speed_sigma > 5.0:
        raise ConfigError(f"'{w('velocity')}' = {_list(velocity)} m/s with speed_sigma = {speed_sigma:g} m/s reaches "
                          "beyond 5 m/s (10 knots), more than an AUV of this class can hold against; give the "
                          "current in m/s")
    if direction_sigma > 180:
        raise ConfigError(f"'{w('direction_sigma_deg')}' = {direction_sigma:g} deg must be <= 180 deg")
    return CurrentSpec(velocity, speed_sigma, speed_tau, direction_sigma, direction_tau, known, seed)


#: (key, first of its 3 entries, what, bound, unit, whose, unit in words): a noise (standard deviation) at or
#: above the bound is no sensor's (1e300 m of position noise made the first step diverge)
NOISE_LIMITS = (("velocity_sigma", 0, "a velocity", 5.0, "m/s", "the velocities'", "m/s"),
                ("velocity_sigma", 3, "a turn-rate", 45.0, "deg/s", "the rates'", "deg/s"),
                ("pose_sigma", 0, "a position", 1000.0, "m", "the positions'", "metres"),
                ("pose_sigma", 3, "an attitude", 45.0, "deg", "the angles'", "degrees"))


def sensors_from_table(t: Table, veh, dt: float) -> SensorSpec:
    w = t._name
    sample = t.number("dt", dt, positive=True)
    check_multiple(sample, dt, w("dt"))
    vel = tuple(t.vector("velocity_sigma", 6, [0.0] * 6, nonnegative=True, spread=True))
    pose = tuple(t.vector("pose_sigma", 6, [0.0] * 6, nonnegative=True, spread=True))
    seed = check_seed(t.raw("seed", 0), w("seed"))
    t.finish()
    for key, first, what, bound, unit, whose, words in NOISE_LIMITS:
        values = vel if key == "velocity_sigma" else pose
        if max(values[first:first + 3]) >= bound:
            raise ConfigError(f"'{w(key)}' = {_list(values)}: {what} noise of {bound:g} {unit} or more is not a "
                              f"sensor; give {whose} standard deviations in {words}")
    return SensorSpec(sample, vel, pose, seed)


def actuation_of(value, thrusters, vehicle_spec: str) -> str:
    if value not in ACTUATION:
        raise ConfigError(f"'actuation' = {value!r} is unknown; choose one of {', '.join(ACTUATION)}")
    if value == "thrusters" and thrusters is None:
        raise ConfigError(f"'actuation' = \"thrusters\" but vehicle '{vehicle_spec}' has no '[[thrusters]]'; add a "
                          "thruster layout to the vehicle file (see the auv150 preset) or use actuation = \"ideal\"")
    return value


LAG_STEPS = 2.0  # RK4 resolves a first-order lag of time constant tau for dt <= tau / 2 (stable to 2.78)


def check_lag_step(thrusters, dt: float) -> None:
    """Refuse a step too long for the thrusters' lag: dt <= time_constant / LAG_STEPS for every thruster."""
    tc = np.asarray(thrusters.time_constant, dtype=float)
    i = int(np.argmin(tc))
    if dt > tc[i] / LAG_STEPS * (1 + 1e-9):
        raise ConfigError(f"dt = {dt:g} s is too long for the thruster lag: '{thrusters.names[i]}' has time_constant "
                          f"= {tc[i]:g} s and RK4 needs dt <= time_constant / {LAG_STEPS:g}; use dt <= "
                          f"{tc[i] / LAG_STEPS:g} s or a larger time_constant")


def build_conditions(scn, *, actuation: str | None = None, current: bool = True, sensors: bool = True,
                     meter: bool = False, current_key=None, sensor_key=None) -> Conditions | None:
    """The :class:`~sosmc.sim.conditions.Conditions` of a scenario, or ``None`` for the paper's ideal loop.

    ``actuation`` overrides the scenario's; ``current`` / ``sensors`` False leave them out; ``meter``
    keeps the thruster layout under ideal actuation to count the electrical energy; the keys replace
    the seeds' (a study's per-run streams).
    """
    act = actuation_of(actuation or scn.actuation, scn.thrusters, scn.vehicle_spec)
    if act == "thrusters" and scn.numerics == "exact":  # other numerics are refused by the caller, with their fix
        check_lag_step(scn.thrusters, scn.dt)
    cur = scn.current.build(key=current_key) if current and scn.current is not None else None
    sen = scn.sensors.build(scn.vehicle, scn.dt, key=sensor_key) if sensors and scn.sensors is not None else None
    thr = scn.thrusters if (act == "thrusters" or meter or cur is not None or sen is not None) else None
    if act == "ideal" and cur is None and sen is None and not meter:
        return None
    return Conditions(thrusters=thr, current=cur, sensors=sen, actuation=act)
