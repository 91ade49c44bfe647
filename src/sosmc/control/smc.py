"""Sliding mode controller with smooth switching (paper §3.1, Eq. 4-19; docs/control.md)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from .._jax import jnp
from ..model import elementary
from ..model.ops import eta_rate, forces, matvec
from ..model.reference import RefPoint
from ..model.terms import jacobian
from ..model.vehicle import Vehicle
from .protocol import Context, Output

CONTROLLER_KINDS = ("smc", "sosmc", "pid", "nmpc")
COSTATE_MODES = ("windowed", "receding", "none")
SURFACES = ("ned", "body")


@dataclasses.dataclass(frozen=True)
class SMC:
    """The sliding mode controller on the free DOFs (a pytree: the gains can be batched with vmap).

    ``S1``, ``S2`` (n x n) sliding surface (Eq. 4); ``lam`` (n) switching gains and ``gamma``
    the switching steepness (Eq. 11). Static: ``surface`` (ned|body). ``A`` = (S1 M^-1 B)^-1,
    ``K`` = A S1 M^-1 and ``Minv`` = M^-1 are filled in by :func:`prepare`, so the compiled
    step never inverts a matrix.
    """

    S1: jax.Array
    S2: jax.Array
    lam: jax.Array
    gamma: jax.Array
    A: jax.Array | None = None
    K: jax.Array | None = None
    Minv: jax.Array | None = None
    surface: str = dataclasses.field(default="ned", metadata=dict(static=True))

    kind = "smc"
    GAINS = ("S1", "S2", "lam", "gamma")
    lookahead = None
    has_rate = False

    def replace(self, **changes) -> "SMC":
        return dataclasses.replace(self, **changes)

    # -- the controller protocol (sosmc.control.protocol)
    def init(self, veh, x0):
        return ()

    def output(self, veh, ctx: Context, x, state) -> Output:
        p = smc_force(veh, self, x, ctx.rp, ctx.current)
        return Output(p.f, p.f1, p.f2, p.f3, p.sigma, jnp.zeros_like(x))

    def rate(self, veh, x, state, x_d):
        return None

    def update(self, veh, state, k, dt):
        return state


jax.tree_util.register_dataclass(SMC, data_fields=["S1", "S2", "lam", "gamma", "A", "K", "Minv"],
                                 meta_fields=["surface"])


def prepare(veh: Vehicle, ctrl):
    """Factor the constant matrices once: M_r^-1, A = (S1 M^-1 B)^-1, K = A S1 M^-1 (Eq. 17-19).

    ``ctrl`` is an :class:`SMC` or any controller holding one as ``smc`` (SOSMC, the tracker).
    """
    if not isinstance(ctrl, SMC):
        return ctrl.replace(smc=prepare(veh, ctrl.smc))
    Minv, A, K = _factors(veh, ctrl.S1)
    return ctrl.replace(A=A, K=K, Minv=Minv)


@jax.jit
def _factors(veh: Vehicle, S1):
    """(M_r^-1, A, K) of :func:`prepare`, compiled as one program (op by op, a scenario took seconds to load)."""
    Minv = jnp.linalg.inv(veh.reduce_matrix(veh.M))
    A = jnp.linalg.inv(S1 @ Minv @ veh.B_r)
    return Minv, A, A @ S1 @ Minv


class SMCParts(NamedTuple):
    """f_SMC = f1 + f2 + f3 (Eq. 16) and the sliding variable sigma (Eq. 4)."""

    f: jax.Array
    f1: jax.Array
    f2: jax.Array
    f3: jax.Array
    sigma: jax.Array


def switching(ctrl: SMC, sigma):
    """Smooth switching F_i = lam_i (1 - e^{-gamma sigma_i}) / (1 + e^{-gamma sigma_i}) = lam_i tanh(gamma sigma_i / 2) (Eq. 11)."""
    return ctrl.lam * elementary.tanh(0.5 * ctrl.gamma * sigma)


def _position_error(veh: Vehicle, ctrl: SMC, eta_r, rp: RefPoint):
    """The surface's position term: eta - eta_d (paper) or J_r(eta)^-1 (eta - eta_d) (``surface = "body"``)."""
    if ctrl.surface == "ned":
        return eta_r - rp.eta
    J_r = veh.reduce_matrix(jacobian(veh.expand(eta_r)))
    return jnp.linalg.solve(J_r, eta_r - rp.eta)


def sliding_surface(veh: Vehicle, ctrl: SMC, x, rp: RefPoint):
    """sigma = S1 (nu - nu_d) + S2 (eta - eta_d) (Eq. 4)."""
    n = veh.n_free
    return ctrl.S1 @ (x[:n] - rp.nu) + ctrl.S2 @ _position_error(veh, ctrl, x[n:], rp)


def smc_force(veh: Vehicle, ctrl: SMC, x, rp: RefPoint, current=None) -> SMCParts:
    """f_SMC = f1 + f2 + f3 imposing sigma' = -F(sigma) on the nominal model (Eq. 16-19).

    f1 = A [S1 M^-1 (C nu + D nu + g) + S1 nu_d']   feed-forward       (Eq. 17)
    f2 = A S2 [eta_d' - J(eta) nu]                   stabilising        (Eq. 18)
    f3 = -A F(sigma)                                 switching          (Eq. 19)
    with A = (S1 M^-1 B)^-1; ``ctrl`` must come from :func:`prepare`. ``current``: a known NED current
    (3, m/s), whose effect on C, D the feed-forward then includes (docs/realism.md).
    """
    n = veh.n_free
    f1 = matvec(ctrl.K, forces(veh, x, v_c=current)) + matvec(ctrl.A, matvec(ctrl.S1, rp.nu_dot))
    eta_dot = eta_rate(veh, x)
    if ctrl.surface == "ned":
        err, err_dot = x[n:] - rp.eta, eta_dot - rp.eta_dot
    else:
        err, err_dot = jax.jvp(lambda e, ed: _position_error(veh, ctrl, e, rp._replace(eta=ed)), (x[n:], rp.eta),
                               (eta_dot, rp.eta_dot))
    f2 = -matvec(ctrl.A, matvec(ctrl.S2, err_dot))
    sigma = matvec(ctrl.S1, x[:n] - rp.nu) + matvec(ctrl.S2, err)
    f3 = -matvec(ctrl.A, switching(ctrl, sigma))
    return SMCParts(f1 + f2 + f3, f1, f2, f3, sigma)
