"""Reference trajectories t -> eta_d(t) with exact derivatives (docs/scenarios.md).

eta_d' and eta_d'' come from forward-mode automatic differentiation, never finite
differences; the desired body velocity is nu_d = J(eta_d)^-1 eta_d' on the free DOFs.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import numpy as np
from jax.custom_derivatives import SymbolicZero

from .._jax import jnp
from ..errors import ConfigError
from . import _components as C
from . import elementary
from .vehicle import Vehicle

REFERENCE_KINDS = ("depth", "heading", "lawnmower")
YAW_MODES = ("series", "tangent")


@dataclasses.dataclass(frozen=True)
class Reference:
    """A reference trajectory (pytree). ``params`` meaning depends on the static ``kind``:

    - ``depth`` (§4.1): [surge_speed, heave_speed, pitch]  -> x = a t, z = b t, theta = c
    - ``heading`` (§4.2): [x_speed, y_speed, yaw]           -> x = a t, y = b t, psi = c (step at t = 0)
    - ``lawnmower`` (§4.3): [W, S, depth] -> x = 2.5 sin(0.1t) + 0.25 (S/15) t, y = (W/2) cos(0.05t), z = depth
      and psi from the N-term series (``yaw = "series"``, radians) or the path tangent.
    Angles in radians, speeds in m/s.
    """

    params: jax.Array
    yaw_coeffs: jax.Array
    kind: str = dataclasses.field(default="depth", metadata=dict(static=True))
    yaw: str = dataclasses.field(default="series", metadata=dict(static=True))

    def replace(self, **changes) -> "Reference":
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(Reference, data_fields=["params", "yaw_coeffs"], meta_fields=["kind", "yaw"])


def lawnmower_yaw_coefficients(terms: int = 100) -> np.ndarray:
    """a_n of psi_d(t) = sum_n a_n sin(n t / 20) (docs/scenarios.md, the authors' form, radians)."""
    n = np.arange(1, terms + 1, dtype=float)
    return (
        ((64 * np.pi**2 / (5 * n) - 40 * np.pi / n) * np.sin(n * np.pi / 10) - (32 * np.pi / n**2) * np.cos(n * np.pi / 10))
        * np.sin(n * np.pi / 2)
        / (20 * np.pi)
    )


def depth_reference(surge_speed=0.25, heave_speed=0.09, pitch_deg=20.0) -> Reference:
    return Reference(jnp.array([surge_speed, heave_speed, np.radians(pitch_deg)]), jnp.zeros(1), "depth")


def heading_reference(x_speed=0.25, y_speed=0.144, yaw_deg=30.0) -> Reference:
    return Reference(jnp.array([x_speed, y_speed, np.radians(yaw_deg)]), jnp.zeros(1), "heading")


def lawnmower_reference(width=25.0, spacing=15.0, depth=50.0, yaw="series", terms=100) -> Reference:
    if yaw not in YAW_MODES:
        raise ConfigError(f"unknown lawn-mower yaw '{yaw}'; choose one of {', '.join(YAW_MODES)}")
    return Reference(
        jnp.array([width, spacing, depth]), jnp.asarray(lawnmower_yaw_coefficients(int(terms))), "lawnmower", yaw
    )


@partial(jax.custom_jvp, nondiff_argnums=(2,))
def trig_series(a, theta, phase: int = 0):
    """sum_n a_n sin(n theta + phase pi/2), n = 1..N: the lawn-mower yaw series (phase 0) and its derivatives.

    Evaluated by Clenshaw's recurrence (one sin and one cos per instant instead of N of each);
    its derivative is the series with coefficients n a_n and the next phase, so derivatives of
    any order stay exact.
    """
    sin_sum, cos_sum = _clenshaw(a, theta)
    return (sin_sum, cos_sum, -sin_sum, -cos_sum)[phase % 4]


#: recurrence steps per iteration of Clenshaw's loop: over a time grid each iteration is one pass through memory,
#: so a table of 20 001 instants is 2 x faster to tabulate in 20-step passes (the same arithmetic, the same bits)
CLENSHAW_UNROLL = 20


@jax.jit
def _clenshaw(a, theta):
    """(sum a_n sin(n theta), sum a_n cos(n theta)) by b_k = a_k + 2 cos(theta) b_{k+1} - b_{k+2}."""
    c = elementary.cos(theta)

    def step(carry, a_k):
        b1, b2 = carry
        return (a_k + 2.0 * c * b1 - b2, b1), None

    z = jnp.zeros_like(theta)
    (b1, b2), _ = jax.lax.scan(step, (z, z), a, reverse=True, unroll=CLENSHAW_UNROLL)
    return b1 * elementary.sin(theta), b1 * c - b2


def _trig_series_jvp(phase, primals, tangents):
    a, theta = primals
    da, dtheta = tangents
    n = jnp.arange(1, a.shape[0] + 1, dtype=float)
    out = trig_series(a, theta, phase)
    tangent = jnp.zeros_like(out)
    if not isinstance(da, SymbolicZero):  # the coefficients are constants in time: usually no term
        tangent = tangent + trig_series(da, theta, phase)
    if not isinstance(dtheta, SymbolicZero):
        tangent = tangent + trig_series(n * a, theta, phase + 1) * dtheta
    return out, tangent


trig_series.defjvp(_trig_series_jvp, symbolic_zeros=True)


def _lawnmower_xy(p, t):
    W, S = p[0], p[1]
    return jnp.stack([2.5 * elementary.sin(0.1 * t) + 0.25 * (S / 15.0) * t, 0.5 * W * elementary.cos(0.05 * t)])


def eta_d(ref: Reference, t):
    """Desired NED pose eta_d(t) = [x, y, z, phi, theta, psi] (docs/scenarios.md)."""
    p = ref.params
    t = jnp.asarray(t, dtype=float)
    zero = 0.0 * t
    if ref.kind == "depth":
        return jnp.stack([p[0] * t, zero, p[1] * t, zero, zero + p[2], zero])
    if ref.kind == "heading":
        return jnp.stack([p[0] * t, p[1] * t, zero, zero, zero, zero + p[2]])
    if ref.kind == "lawnmower":
        xy = _lawnmower_xy(p, t)
        if ref.yaw == "series":
            psi = trig_series(ref.yaw_coeffs, t / 20.0)
        else:
            vx, vy = jax.jvp(lambda s: _lawnmower_xy(p, s), (t,), (jnp.ones_like(t),))[1]
            psi = jnp.arctan2(vy, vx)
        return jnp.stack([xy[0], xy[1], zero + p[2], zero, zero, psi])
    raise ConfigError(f"unknown reference kind '{ref.kind}'; choose one of {', '.join(REFERENCE_KINDS)}")


class RefPoint(NamedTuple):
    """The reference at one instant, on the free DOFs: eta_d, eta_d', nu_d, nu_d' (each length n_free)."""

    eta: jax.Array
    eta_dot: jax.Array
    nu: jax.Array
    nu_dot: jax.Array

    @property
    def x(self):
        """x_d = [nu_d; eta_d] (Eq. 20)."""
        return jnp.concatenate([self.nu, self.eta])


def _nu_d(veh: Vehicle, ref: Reference, t):
    eta, eta_dot = jax.jvp(lambda s: eta_d(ref, s), (t,), (jnp.ones_like(t),))
    nu = C.inverse_kinematics(veh, C.attitude([eta[i] for i in range(6)]), [eta_dot[i] for i in range(6)])
    return jnp.stack(nu), (eta, eta_dot)


def reference_point(veh: Vehicle, ref: Reference, t) -> RefPoint:
    """eta_d, eta_d' and nu_d = J_r(eta_d)^-1 eta_d', nu_d' at time t, all exact (forward-mode AD)."""
    t = jnp.asarray(t, dtype=float)
    (nu, (eta, eta_dot)), (nu_dot, _) = jax.jvp(lambda s: _nu_d(veh, ref, s), (t,), (jnp.ones_like(t),))
    return RefPoint(veh.reduce(eta), veh.reduce(eta_dot), nu, nu_dot)
