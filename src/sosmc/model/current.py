"""Ocean current: a constant NED velocity with first-order Gauss-Markov speed and direction (docs/realism.md).

The horizontal current has speed V = max(V0 + dV, 0) and direction beta = beta0 + dbeta (the
direction it flows towards, from north through east), V0 and beta0 those of the constant NED
velocity; the vertical component is constant. Each deviation is a first-order Gauss-Markov
process dx' = -dx / tau + w (Fossen 2021 §8.3) with stationary standard deviation sigma, sampled
exactly at the loop's step h: dx_{k+1} = a dx_k + sigma sqrt(1 - a^2) xi_k, a = exp(-h / tau),
xi_k ~ N(0, 1), and started from its stationary law. The current is held over each step.

The plant sees it through the relative velocity nu_r = nu - nu_c, nu_c = [R(Theta)' v_c; 0]
(:func:`sosmc.model._components.current_forces`).
"""

from __future__ import annotations

import dataclasses

import jax

from .._jax import jnp
from . import elementary


@dataclasses.dataclass(frozen=True)
class Current:
    """A current (a JAX pytree): ``velocity`` (3, m/s, NED) and the Gauss-Markov time constants ``speed_tau``,
    ``direction_tau`` (s) and stationary standard deviations ``speed_sigma`` (m/s), ``direction_sigma`` (rad);
    ``key`` the PRNG key of its random walk (``jax.random.PRNGKey(seed)``). Static: ``known``, whether the
    controllers are told the current (docs/realism.md)."""

    velocity: jax.Array
    speed_tau: jax.Array
    speed_sigma: jax.Array
    direction_tau: jax.Array
    direction_sigma: jax.Array
    key: jax.Array
    known: bool = dataclasses.field(default=False, metadata=dict(static=True))

    def replace(self, **changes) -> "Current":
        return dataclasses.replace(self, **changes)

    @staticmethod
    def constant(velocity, known: bool = False) -> "Current":
        """A constant current of NED ``velocity`` (m/s)."""
        one = jnp.asarray(1.0)
        return Current(jnp.asarray(velocity, dtype=float), one, 0.0 * one, one, 0.0 * one, jax.random.PRNGKey(0),
                       known)


jax.tree_util.register_dataclass(
    Current, data_fields=["velocity", "speed_tau", "speed_sigma", "direction_tau", "direction_sigma", "key"],
    meta_fields=["known"],
)


def _tau_sigma(cur: Current):
    return jnp.stack([cur.speed_tau, cur.direction_tau]), jnp.stack([cur.speed_sigma, cur.direction_sigma])


def gauss_markov_start(cur: Current):
    """The deviations (dV, dbeta) at t = 0, drawn from the stationary law N(0, sigma^2)."""
    _, sigma = _tau_sigma(cur)
    return sigma * elementary.normal(jax.random.fold_in(cur.key, 0), (2,))


def gauss_markov_step(cur: Current, dev, h, k):
    """The deviations after step k (of h): a dev + sigma sqrt(1 - a^2) xi_k, a = exp(-h / tau) (exact sampling)."""
    tau, sigma = _tau_sigma(cur)
    key = jax.random.fold_in(jax.random.fold_in(cur.key, 1), k)
    a = jnp.exp(-h / tau)
    return a * dev + sigma * jnp.sqrt(1.0 - a * a) * elementary.normal(key, (2,))


def current_ned(cur: Current, dev):
    """The current's NED velocity (3, m/s) for the deviations ``dev`` = (dV, dbeta)."""
    vn, ve, vd = cur.velocity[0], cur.velocity[1], cur.velocity[2]
    s2 = vn * vn + ve * ve
    speed0 = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)  # no nan gradient at zero speed
    beta0 = jnp.arctan2(ve, vn)
    speed = jnp.maximum(speed0 + dev[0], 0.0)
    beta = beta0 + dev[1]
    return jnp.stack([speed * elementary.cos(beta), speed * elementary.sin(beta), vd])
