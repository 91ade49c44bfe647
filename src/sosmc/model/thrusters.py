"""Thrusters: allocation of the controller's generalized force, saturation, lag and electrical power (docs/realism.md).

A layout of p thrusters, thruster i at position r_i (m, body frame) pushing along the unit
direction d_i, delivers the generalized force tau = T u with the thrust configuration matrix
T = [d_i; r_i x d_i] (6 x p) and the thrusts u (N). The force a controller asks for, B f, is
allocated to thruster commands by the weighted least-norm solution of T_r u = tau_r on the free
DOFs (the locked rows are not controlled), saturated at each thruster's limits with the part the
saturated thrusters cannot give redistributed over the others (:func:`allocate`). Each thruster
follows its command through a first-order lag with a rate limit (:func:`thrust_rate`), and draws
the electrical power of actuator-disk momentum theory or of a tabulated curve (:func:`power`).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._jax import jnp
from .ops import cond, matvec

WATER_DENSITY = 1025.0  # kg/m^3, sea water


@dataclasses.dataclass(frozen=True)
class Thrusters:
    """A thruster layout and the vehicle's battery (a JAX pytree; every array has the thruster axis last).

    ``T`` (6 x p) configuration matrix [d; r x d]; ``forward``, ``reverse`` (p, N, both > 0): the
    thrust limits, u in [-reverse, forward]; ``time_constant`` (p, s); ``rate_limit`` (p, N/s, inf:
    none); ``weight`` (p): the allocation minimises sum weight_i u_i^2; ``power_coeff`` (p):
    1 / (eta sqrt(2 rho A)) of momentum theory, P = power_coeff |u|^(3/2); ``curve_thrust``,
    ``curve_power`` (p x K): a tabulated thrust (N, increasing) -> electrical power (W) curve used
    where ``tabulated`` (p, bool); ``hotel`` (W) the load of everything but the thrusters;
    ``capacity`` (Wh) the battery. Static: ``names``, ``free`` (the vehicle's free DOFs), ``curves`` (whether any
    thruster has a tabulated curve: :func:`prepare_thrusters` finds out; without, :func:`power` looks none up).
    ``alloc`` (p x n) the weighted pseudo-inverse on the free DOFs, filled in by :func:`prepare_thrusters`;
    ``alloc_sets`` (2^p x p x n, for p <= ``TABLED``) the same over every subset of the thrusters (subset m: those
    i with bit i of m set), which the redistribution of :func:`allocate` looks up instead of decomposing in the loop.
    """

    T: jax.Array
    forward: jax.Array
    reverse: jax.Array
    time_constant: jax.Array
    rate_limit: jax.Array
    weight: jax.Array
    power_coeff: jax.Array
    curve_thrust: jax.Array
    curve_power: jax.Array
    tabulated: jax.Array
    hotel: jax.Array
    capacity: jax.Array
    alloc: jax.Array | None = None
    alloc_sets: jax.Array | None = None
    names: tuple[str, ...] = dataclasses.field(default=(), metadata=dict(static=True))
    free: tuple[int, ...] = dataclasses.field(default=(0, 1, 2, 3, 4, 5), metadata=dict(static=True))
    curves: bool = dataclasses.field(default=True, metadata=dict(static=True))

    @property
    def count(self) -> int:
        return len(self.names)

    def replace(self, **changes) -> "Thrusters":
        """A copy with fields changed; a prepared layout whose allocation they change is prepared again."""
        new = dataclasses.replace(self, **changes)
        if self.alloc is not None and "alloc" not in changes and {"T", "weight", "tabulated"} & set(changes):
            new = prepare_thrusters(new)
        return new


jax.tree_util.register_dataclass(
    Thrusters,
    data_fields=["T", "forward", "reverse", "time_constant", "rate_limit", "weight", "power_coeff", "curve_thrust",
                 "curve_power", "tabulated", "hotel", "capacity", "alloc", "alloc_sets"],
    meta_fields=["names", "free", "curves"],
)


def configuration_matrix(positions, directions) -> np.ndarray:
    """T = [d_i; r_i x d_i] (6 x p) of thrusters at r_i (m) pushing along the unit vectors d_i."""
    r = np.asarray(positions, dtype=float).reshape(-1, 3)
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    return np.concatenate([d.T, np.cross(r, d).T], axis=0)


def momentum_power_coeff(diameter, efficiency, density: float = WATER_DENSITY):
    """1 / (eta sqrt(2 rho A)), A = pi D^2 / 4: P = coeff |u|^(3/2) (actuator-disk momentum theory, no inflow)."""
    area = np.pi * np.asarray(diameter, dtype=float) ** 2 / 4.0
    return 1.0 / (np.asarray(efficiency, dtype=float) * np.sqrt(2.0 * density * area))


def _weighted_pinv(Tr, weight, active):
    """W^-1 T_r' (T_r W^-1 T_r')^+ over the active thrusters (p x n); inactive ones get no share."""
    winv = jnp.where(active, 1.0 / weight, 0.0)
    G = (Tr * winv) @ Tr.T
    # the pseudo-inverse of G through its eigen-decomposition: robust when the active set loses rank
    vals, vecs = jnp.linalg.eigh(G)
    cut = 1e-10 * jnp.max(jnp.abs(vals))
    inv_vals = jnp.where(vals > cut, 1.0 / jnp.where(vals > cut, vals, 1.0), 0.0)
    return (winv[:, None] * Tr.T) @ (vecs * inv_vals) @ vecs.T


#: the most thrusters whose allocations over every subset are tabulated (256 subsets); more decompose in the loop
TABLED = 8


def prepare_thrusters(thr: Thrusters) -> Thrusters:
    """Fill in the least-norm allocation matrix W^-1 T_r' (T_r W^-1 T_r')^-1 on the free DOFs, and the same over
    every subset of active thrusters (``alloc_sets``), once, outside the loop."""
    Tr = thr.T[list(thr.free), :]
    p = thr.weight.shape[-1]
    sets = None
    if p <= TABLED:
        active = (np.arange(2**p)[:, None] >> np.arange(p)) & 1 == 1
        sets = _prepared_sets(Tr, thr.weight, jnp.asarray(active))
    try:
        curves = bool(np.any(np.asarray(thr.tabulated)))
    except jax.errors.TracerArrayConversionError:  # prepared inside a trace: look the curves up
        curves = True
    return thr.replace(alloc=_prepared_pinv(Tr, thr.weight, jnp.ones(thr.weight.shape, bool)), alloc_sets=sets,
                       curves=curves)


_prepared_pinv = jax.jit(_weighted_pinv)  # one compiled program at load time, not a dispatch per operation
_prepared_sets = jax.jit(jax.vmap(_weighted_pinv, in_axes=(None, None, 0)))


def _subset_pinv(thr: Thrusters, Tr, active):
    """The weighted pseudo-inverse over the ``active`` thrusters: looked up in ``alloc_sets`` where tabulated (an
    eigen-decomposition per step and pass was most of a loop's time, and the compiled C loop has none)."""
    if thr.alloc_sets is None:
        return _weighted_pinv(Tr, thr.weight, active)
    index = jnp.sum(jnp.where(active, np.left_shift(1, np.arange(active.shape[-1])), 0))
    return jnp.take(thr.alloc_sets, index, axis=0, mode="clip")


def allocate(thr: Thrusters, tau_r):
    """Thruster commands u for the free-DOF generalized force ``tau_r`` (n): least-norm, saturated, redistributed.

    Pass 0 is the weighted least-norm solution u = W^-1 T_r' (T_r W^-1 T_r')^-1 tau_r (exact when no
    limit is reached: T_r u = tau_r). Each following pass fixes the thrusters whose command left its
    limits at that limit and allocates what they leave undone, tau_r - T_r u_fixed, over the others;
    after p passes (or when every thruster is fixed) the commands are clipped to the limits.
    Returns (u, saturated): ``saturated`` is true when the thrusters cannot deliver ``tau_r``: T_r u misses it
    by more than rounding (a demand the redistribution meets within the limits is not saturated).
    """
    Tr = thr.T[list(thr.free), :]
    u = matvec(thr.alloc, tau_r)
    over = (u > thr.forward) | (u < -thr.reverse)
    # A pass that fixes no new thruster leaves the next one nothing to change (it would compute the same u again),
    # and with no command beyond its limits the passes would allocate tau_r over all thrusters again: u itself.
    # So those are skipped (ops.cond: batched on the CPU, a pass runs where some run needs it, the layout shared by
    # the runs left unbatched; the compiled loop runs a pass only where some run of the tile needs it).
    u = cond(jnp.any(over), _redistribute, lambda u, over, thr, tau_r: u, u, over, thr, tau_r)
    u = jnp.clip(u, -thr.reverse, thr.forward)
    miss = tau_r - matvec(Tr, u)
    scale = jnp.sum(jnp.abs(Tr), axis=1) * jnp.maximum(thr.forward.max(), thr.reverse.max())
    return u, jnp.any(jnp.abs(miss) > 1e-9 * scale)


def _pass(state, thr: Thrusters, tau_r):
    """One pass of :func:`allocate`'s redistribution: the thrusters ``fixed`` so far held at their limits, what
    they leave undone allocated over the others. Returns (u, fixed now, whether a thruster was newly fixed)."""
    u, fixed, _ = state
    Tr = thr.T[list(thr.free), :]
    lo, hi = -thr.reverse, thr.forward
    u_fixed = jnp.where(fixed, jnp.clip(u, lo, hi), 0.0)
    rest = tau_r - matvec(Tr, u_fixed)
    share = matvec(_subset_pinv(thr, Tr, ~fixed), rest)
    u = jnp.where(fixed, u_fixed, share)
    now = fixed | (u > hi) | (u < lo)
    return u, now, jnp.any(now != fixed)


def _redistribute(u, over, thr: Thrusters, tau_r):
    """Up to p - 1 passes (:func:`_pass`) from the thrusters ``over`` their limits, each only while the last one
    fixed a new thruster."""
    state = _pass((u, over, True), thr, tau_r)
    for _ in range(thr.count - 2):
        state = cond(state[2], _pass, lambda s, thr, tau_r: s, state, thr, tau_r)
    return state[0]


def thrust_rate(thr: Thrusters, u, command):
    """u' of the thrusters: the first-order lag (command - u) / time_constant, limited to +-rate_limit."""
    return jnp.clip((command - u) / thr.time_constant, -thr.rate_limit, thr.rate_limit)


def delivered_force(thr: Thrusters, u):
    """The generalized force T u the thrusters deliver (6-vector, full DOFs)."""
    return matvec(thr.T, u)


def power(thr: Thrusters, u):
    """Electrical power of each thruster (W): P = coeff |u|^(3/2) (momentum theory) or the tabulated curve."""
    mag = jnp.abs(u)
    # |u|^(3/2) as |u| sqrt(|u|), the root taken of 1 at u = 0 so that the gradient there is 0, not nan
    theory = thr.power_coeff * mag * jnp.sqrt(jnp.where(mag > 0, mag, 1.0))
    if not thr.curves:
        return theory
    # thruster by thruster (not vmap): each lookup is then a plain gather, which the compiled C loop translates
    table = jnp.stack([jnp.interp(u[i], thr.curve_thrust[i], thr.curve_power[i]) for i in range(u.shape[0])])
    return jnp.where(thr.tabulated, table, theory)


def endurance_hours(thr: Thrusters, energy_Wh, duration_s):
    """Hours the battery lasts at the mean power of a run that used ``energy_Wh`` in ``duration_s`` seconds."""
    return thr.capacity * (duration_s / 3600.0) / energy_Wh
