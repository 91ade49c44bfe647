"""What the ideal loop leaves out: thrusters, an ocean current and noisy sensors (docs/realism.md).

:class:`Conditions` is one optional argument of :func:`sosmc.sim.loop.closed_loop` (a pytree, so
a batch of them, e.g. one PRNG key per run, goes through ``vmap``). Without it the loop is the
paper's: ideal actuation B f, still water, the exact state fed back.

- ``actuation = "thrusters"``: the controller's force is allocated to the ``thrusters``, which
  saturate and lag (:mod:`sosmc.model.thrusters`); the plant gets what they deliver. With
  ``actuation = "ideal"`` a thruster layout only meters the electrical energy: each step's force
  is allocated without limits and held, and its power counted.
- ``current``: the plant's hydrodynamic terms act on the relative velocity
  (:mod:`sosmc.model.current`); the controllers are told the current only if it is ``known``.
- ``sensors``: the controllers see x + noise, sampled every ``sensors.every`` steps and held
  between samples (the control itself is held over ``control_dt``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax

from .._jax import jnp
from ..model import elementary
from ..model.current import Current, current_ned, gauss_markov_start, gauss_markov_step
from ..model.ops import matvec
from ..model.thrusters import Thrusters, allocate

#: Folded into the key of a seed (in a study: of run i) for its current's and its sensor noise's streams, which are
#: then fold_in(S, 1) and fold_in(S, 2) of that S (:func:`stream_key`). A random plant draws its fields from
#: split(key, 8), and with JAX's partitionable threefry split(k, n)[j] is fold_in(k, j): a small tag would reuse a
#: plant field's key when the seeds are equal.
STREAMS = 0x7FFFFFFF


def stream_key(seed: int, which: int):
    """The key of the stream ``which`` (1: the current, 2: the sensor noise) of ``seed``:
    fold_in(fold_in(PRNGKey(seed), STREAMS), which)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), STREAMS), which)

ACTUATION = ("ideal", "thrusters")


@dataclasses.dataclass(frozen=True)
class Sensors:
    """State measurement: Gaussian noise of standard deviation ``sigma`` (2n, free-DOF x = [nu; eta], SI units,
    rad and rad/s) from the PRNG key ``key``, sampled every ``every`` steps of the loop (static) and held
    between samples."""

    sigma: jax.Array
    key: jax.Array
    every: int = dataclasses.field(default=1, metadata=dict(static=True))


jax.tree_util.register_dataclass(Sensors, data_fields=["sigma", "key"], meta_fields=["every"])


@dataclasses.dataclass(frozen=True)
class Conditions:
    """The realism layer of one run (a pytree; ``None`` parts are absent; the current and the sensors carry
    their own PRNG keys)."""

    thrusters: Thrusters | None = None
    current: Current | None = None
    sensors: Sensors | None = None
    actuation: str = dataclasses.field(default="ideal", metadata=dict(static=True))

    def replace(self, **changes) -> "Conditions":
        return dataclasses.replace(self, **changes)

    @property
    def lagged(self) -> bool:
        """Whether the plant is driven by thrusters with their own state (``actuation = "thrusters"``)."""
        return self.actuation == "thrusters" and self.thrusters is not None


jax.tree_util.register_dataclass(Conditions, data_fields=["thrusters", "current", "sensors"],
                                 meta_fields=["actuation"])


class EnvState(NamedTuple):
    """The conditions' part of the loop's carry (``()`` where a part is absent)."""

    meas: Any    # the held measurement of x (sensors)
    thrust: Any  # the thrusts u (N) of a lagged layout
    dev: Any     # the current's Gauss-Markov deviations (dV, dbeta)


def initial_state(cond: Conditions | None, x0) -> EnvState | tuple:
    if cond is None:
        return ()
    meas = jnp.zeros_like(x0) if cond.sensors is not None else ()
    thrust = jnp.zeros(cond.thrusters.count) if cond.lagged else ()
    dev = ()
    if cond.current is not None:
        dev = gauss_markov_start(cond.current)
    return EnvState(meas, thrust, dev)


def measure(cond: Conditions, env: EnvState, x, k):
    """The measurement the controller sees at step k: x + sigma xi, resampled every ``sensors.every`` steps."""
    if cond.sensors is None:
        return x, env.meas
    sen = cond.sensors

    def fresh():
        return x + sen.sigma * elementary.normal(jax.random.fold_in(sen.key, k), x.shape)

    # a cond on the step number, which every run of a batch shares: the noise is drawn at the sampling steps only
    meas = fresh() if sen.every == 1 else jax.lax.cond(k % sen.every == 0, fresh, lambda: env.meas)
    return meas, meas


def current_now(cond: Conditions, env: EnvState):
    """The NED current (3, m/s) over the step, or ``None`` in still water."""
    return None if cond.current is None else current_ned(cond.current, env.dev)


def next_deviation(cond: Conditions, env: EnvState, k, h):
    if cond.current is None:
        return env.dev
    return gauss_markov_step(cond.current, env.dev, h, k)


def thrust_demand(veh, thr: Thrusters, f, limited: bool):
    """The thrusts for the controller's force f: allocated and saturated (``limited``) or unlimited least-norm.

    Returns (u, saturated): ``saturated`` when the thrusters, within their limits, cannot deliver B f
    (:func:`~sosmc.model.thrusters.allocate`; with ideal actuation: would not have delivered it).
    """
    tau_r = matvec(veh.B_r, f)
    limited_u, saturated = allocate(thr, tau_r)
    if limited:
        return limited_u, saturated
    return matvec(thr.alloc, tau_r), saturated


__all__ = ["ACTUATION", "Conditions", "Sensors", "Current", "Thrusters", "EnvState"]
