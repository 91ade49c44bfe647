"""Sliding mode controller with smooth switching (paper §3.1, Eq. 4-19; SPEC §5)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from ..model import _components as C
from .._jax import jnp
from ..model.reference import RefPoint
from ..model.vehicle import Vehicle
from ..model.terms import jacobian

CONTROLLER_KINDS = ("smc", "sosmc")
COSTATE_MODES = ("windowed", "receding", "none")
SURFACES = ("ned", "body")


@dataclasses.dataclass(frozen=True)
class Controller:
    """Gains of SMC and SOSMC on the free DOFs (a pytree: the arrays can be batched with vmap).

    ``S1``, ``S2`` (n x n) sliding surface (Eq. 4); ``lam`` (n) switching gains and ``gamma``
    the switching steepness (Eq. 11); ``delta`` (m) SOSMC step (Eq. 26); ``Q`` (2n x 2n), ``U``
    (m x m) cost weights (Eq. 20). Static: ``kind`` (smc|sosmc), ``costate``
    (windowed|receding|none), ``surface`` (ned|body), ``window`` T_w (s), ``horizon`` T_h (s),
    ``prediction_dt`` (s). ``A`` = (S1 M^-1 B)^-1 and ``K`` = A S1 M^-1 are filled in by
    :func:`prepare` so the compiled step never inverts a matrix.
    """

    S1: jax.Array
    S2: jax.Array
    lam: jax.Array
    gamma: jax.Array
    delta: jax.Array
    Q: jax.Array
    U: jax.Array
    A: jax.Array | None = None
    K: jax.Array | None = None
    Minv: jax.Array | None = None
    kind: str = dataclasses.field(default="sosmc", metadata=dict(static=True))
    costate: str = dataclasses.field(default="windowed", metadata=dict(static=True))
    surface: str = dataclasses.field(default="ned", metadata=dict(static=True))
    window: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    horizon: float = dataclasses.field(default=2.0, metadata=dict(static=True))
    prediction_dt: float = dataclasses.field(default=0.1, metadata=dict(static=True))

    def replace(self, **changes) -> "Controller":
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    Controller,
    data_fields=["S1", "S2", "lam", "gamma", "delta", "Q", "U", "A", "K", "Minv"],
    meta_fields=["kind", "costate", "surface", "window", "horizon", "prediction_dt"],
)


def prepare(veh: Vehicle, ctrl: Controller) -> Controller:
    """Factor the constant matrices once: M_r^-1, A = (S1 M^-1 B)^-1, K = A S1 M^-1 (Eq. 17-19)."""
    Minv = jnp.linalg.inv(veh.reduce_matrix(veh.M))
    A = jnp.linalg.inv(ctrl.S1 @ Minv @ veh.B_r)
    return ctrl.replace(A=A, K=A @ ctrl.S1 @ Minv, Minv=Minv)


class SMCParts(NamedTuple):
    """f_SMC = f1 + f2 + f3 (Eq. 16) and the sliding variable sigma (Eq. 4)."""

    f: jax.Array
    f1: jax.Array
    f2: jax.Array
    f3: jax.Array
    sigma: jax.Array


def switching(ctrl: Controller, sigma):
    """Smooth switching F_i = lam_i (1 - e^{-gamma sigma_i}) / (1 + e^{-gamma sigma_i}) = lam_i tanh(gamma sigma_i / 2) (Eq. 11)."""
    return ctrl.lam * jnp.tanh(0.5 * ctrl.gamma * sigma)


def _position_error(veh: Vehicle, ctrl: Controller, eta_r, rp: RefPoint):
    """The surface's position term: eta - eta_d (paper) or J_r(eta)^-1 (eta - eta_d) (``surface = "body"``)."""
    if ctrl.surface == "ned":
        return eta_r - rp.eta
    J_r = veh.reduce_matrix(jacobian(veh.expand(eta_r)))
    return jnp.linalg.solve(J_r, eta_r - rp.eta)


def sliding_surface(veh: Vehicle, ctrl: Controller, x, rp: RefPoint):
    """sigma = S1 (nu - nu_d) + S2 (eta - eta_d) (Eq. 4)."""
    n = veh.n_free
    return ctrl.S1 @ (x[:n] - rp.nu) + ctrl.S2 @ _position_error(veh, ctrl, x[n:], rp)


def smc_force(veh: Vehicle, ctrl: Controller, x, rp: RefPoint) -> SMCParts:
    """f_SMC = f1 + f2 + f3 imposing sigma' = -F(sigma) on the nominal model (Eq. 16-19).

    f1 = A [S1 M^-1 (C nu + D nu + g) + S1 nu_d']   feed-forward       (Eq. 17)
    f2 = A S2 [eta_d' - J(eta) nu]                   stabilising        (Eq. 18)
    f3 = -A F(sigma)                                 switching          (Eq. 19)
    with A = (S1 M^-1 B)^-1; ``ctrl`` must come from :func:`prepare`.
    """
    n = veh.n_free
    nu, eta = C.full(veh, x[:n]), C.full(veh, x[n:])
    f1 = C.vadd(C.mv(ctrl.K, C.nominal_terms(veh, nu, eta).n), C.mv(ctrl.A, C.mv(ctrl.S1, C.comps(rp.nu_dot))))
    eta_dot = C.free(veh, C.kinematics(eta, nu))
    if ctrl.surface == "ned":
        err_dot = C.vsub(eta_dot, C.comps(rp.eta_dot))
        err = C.vsub(C.comps(x[n:]), C.comps(rp.eta))
    else:
        err, err_dot = jax.jvp(lambda e, ed: _position_error(veh, ctrl, e, rp._replace(eta=ed)), (x[n:], rp.eta),
                               (C.stack(eta_dot, x[0]), rp.eta_dot))
        err, err_dot = C.comps(err), C.comps(err_dot)
    f2 = [C.neg(v) for v in C.mv(ctrl.A, C.mv(ctrl.S2, err_dot))]
    sigma = C.vadd(C.mv(ctrl.S1, C.vsub(C.comps(x[:n]), C.comps(rp.nu))), C.mv(ctrl.S2, err))
    f3 = [C.neg(v) for v in C.mv(ctrl.A, C.comps(switching(ctrl, C.stack(sigma, x[0]))))]
    f1, f2, f3, sigma = (C.stack(v, x[0]) for v in (f1, f2, f3, sigma))
    return SMCParts(f1 + f2 + f3, f1, f2, f3, sigma)
