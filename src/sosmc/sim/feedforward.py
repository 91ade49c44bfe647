"""Where the controller's feed-forward comes from: the exact reference, or the authors' Simulink blocks (docs/numerics.md).

``exact`` (docs/scenarios.md, docs/numerics.md): eta_d', nu_d and nu_d' from forward-mode AD, tabulated on the step grid.

``derivative``: what the authors' Simulink model computes. eta_d' is a ``Derivative`` block of
eta_d(t); nu_d = J(eta_d)^-1 eta_d' at the desired angles; nu_d' is a ``Derivative`` block of
nu_d. A Derivative block stores the input and time of its two latest *major* steps (updated
after each major step's outputs) and outputs (u(t) - u_r)/(t - t_r), with t_r the newest stored
time strictly before t, or 0 when there is none (the first evaluation, t = 0). So the model
starts with eta_d' = nu_d = nu_d' = 0 and over the first step sees nu_d' ~ nu_d / (c_i h): a
start-up force spike. The stored samples travel in the loop's carry (:class:`Derivatives`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from .._jax import jnp
from ..model.ops import body_velocity
from ..model.reference import RefPoint, Reference, eta_d

FEEDFORWARD = ("exact", "derivative")


class Derivatives(NamedTuple):
    """The stored major-step samples of the two Derivative blocks: times (2,), eta_d and nu_d (2, n), older first."""

    t: jax.Array
    eta: jax.Array
    nu: jax.Array
    count: jax.Array  # how many samples are stored (0, 1 or 2)

    @staticmethod
    def empty(n: int) -> "Derivatives":
        return Derivatives(jnp.zeros(2), jnp.zeros((2, n)), jnp.zeros((2, n)), jnp.asarray(0))


def slope(t_store, u_store, count, t, u):
    """A Simulink Derivative block's output at time t for input u: (u - u_r)/(t - t_r), t_r the newest stored
    time strictly before t; 0 when no stored time is before t."""
    newer = (count >= 1) & (t_store[1] < t)
    older = (count >= 2) & (t_store[0] < t)
    ok = newer | older
    t_r = jnp.where(newer, t_store[1], t_store[0])
    u_r = jnp.where(newer, u_store[1], u_store[0])
    return jnp.where(ok, (u - u_r) / jnp.where(ok, t - t_r, 1.0), 0.0 * u)


def store(db: Derivatives, t, rp: RefPoint) -> Derivatives:
    """The blocks after a major step's outputs at time t: (t, eta_d(t)) and (t, nu_d(t)) become the newest samples."""
    push = lambda old, new: jnp.stack([old[1], new])  # noqa: E731
    return Derivatives(push(db.t, t), push(db.eta, rp.eta), push(db.nu, rp.nu), jnp.minimum(db.count + 1, 2))


def derivative_point(veh, ref: Reference, db: Derivatives, t) -> RefPoint:
    """The reference the authors' controller sees at time t: exact eta_d, the rest through the Derivative blocks."""
    e = eta_d(ref, t)
    eta = jnp.stack([e[i] for i in veh.free])
    eta_dot = slope(db.t, db.eta, db.count, t, eta)
    nu = body_velocity(veh, eta, eta_dot)
    return RefPoint(eta, eta_dot, nu, slope(db.t, db.nu, db.count, t, nu))


@dataclasses.dataclass(frozen=True)
class Numerics:
    """How the loop integrates: ``integrator`` (rk4 | ode5), ``hold`` (control computed at the start of each
    step and held, or evaluated at every stage) and ``feedforward`` (exact | derivative)."""

    integrator: str = "rk4"
    hold: bool = True
    feedforward: str = "exact"


NUMERICS = {
    "exact": Numerics("rk4", True, "exact"),          # docs/numerics.md: the package's default
    "authors": Numerics("ode5", False, "derivative"),  # docs/numerics.md: the authors' Simulink model
}
