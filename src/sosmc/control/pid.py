"""PID per free DOF in body axes, derivative on measurement, clamped integrator (docs/control.md, "PID").

The law on the free DOFs (n of them, the vehicle fully actuated: B_r square):

    e_b = J_r(eta)^-1 (eta - eta_d)                      the NED pose error in body axes
    tau_r = -K_p e_b - K_i z - K_d (nu - nu_d) [+ D(nu_d) nu_d + g(eta)]
    f = B_r^-1 tau_r

with the integrator state z' = e_b held within |z_i| <= z_max,i = integral_limit_i / K_i,i (anti-windup by
clamping: z_i' = 0 while z_i is at a bound and e_b,i pushes it outward; ``update`` clips z after each step,
which RK4 may overshoot). The D term acts on the measured velocity nu against the reference's own velocity
nu_d, so a step in eta_d gives no derivative kick. The bracket is the optional feed-forward (``feedforward``):
the nominal model's damping at the reference velocity and its restoring force at the measured pose.

Default gains (:func:`pole_placement`, :func:`linear_model`): a triple pole at -omega per DOF on the decoupled
linearised model m_i s^2 + d_i s + k_i, i.e. K_d = 3 omega m - d, K_p = 3 omega^2 m - k, K_i = omega^3 m.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._jax import jnp
from ..model import _components as C
from ..model.ops import matvec
from ..model.vehicle import Vehicle
from .protocol import Context, Output


@dataclasses.dataclass(frozen=True)
class PID:
    """The PID on the free DOFs (a pytree: the gains batch with vmap).

    ``Kp``, ``Ki``, ``Kd`` (n) diagonal gains (N/m, N/(m s), N s/m; N m per rad for the angles);
    ``limit`` (n) the integral force bound (N or N m, ``inf``: no clamp); ``Binv`` (m x n) = B_r^-1,
    filled in by :func:`prepare_pid`. Static: ``feedforward`` (add D(nu_d) nu_d + g(eta)).
    """

    Kp: jax.Array
    Ki: jax.Array
    Kd: jax.Array
    limit: jax.Array
    Binv: jax.Array | None = None
    feedforward: bool = dataclasses.field(default=False, metadata=dict(static=True))

    kind = "pid"
    GAINS = ("Kp", "Ki", "Kd", "limit")
    lookahead = None
    has_rate = True  # the integral of the body-frame error

    def replace(self, **changes) -> "PID":
        return dataclasses.replace(self, **changes)

    @property
    def z_max(self):
        """The integrator's bound integral_limit / K_i per DOF (inf where K_i = 0: no integral action)."""
        return jnp.where(self.Ki > 0, self.limit / jnp.where(self.Ki > 0, self.Ki, 1.0), jnp.inf)

    # -- the controller protocol (sosmc.control.protocol)
    def init(self, veh, x0):
        return jnp.zeros(veh.n_free, dtype=x0.dtype)

    def output(self, veh, ctx: Context, x, state) -> Output:
        n = veh.n_free
        rp = ctx.rp
        e_b = body_error(veh, x[n:], rp.eta)
        fb = -self.Kp * e_b - self.Ki * state - self.Kd * (x[:n] - rp.nu)
        f2 = matvec(self.Binv, fb)
        if self.feedforward:
            f1 = matvec(self.Binv, feedforward_force(veh, x[n:], rp.nu))
        else:
            f1 = jnp.zeros_like(f2)
        # the records' "sigma" slot holds the integrator state z (docs/control.md)
        return Output(f1 + f2, f1, f2, jnp.zeros_like(f2), state, jnp.zeros_like(x))

    def rate(self, veh, x, state, x_d):
        n = veh.n_free
        e_b = body_error(veh, x[n:], x_d[n:])
        zm = self.z_max
        outward = ((state >= zm) & (e_b > 0)) | ((state <= -zm) & (e_b < 0))
        return jnp.where(outward, 0.0, e_b)

    def update(self, veh, state, k, dt):
        zm = self.z_max
        return jnp.clip(state, -zm, zm)


jax.tree_util.register_dataclass(PID, data_fields=["Kp", "Ki", "Kd", "limit", "Binv"], meta_fields=["feedforward"])


def body_error(veh: Vehicle, eta_r, eta_d_r):
    """e_b = J_r(eta)^-1 (eta - eta_d) on the free DOFs (the SMC's ``surface = "body"`` mapping)."""
    e = eta_r - eta_d_r
    return jnp.stack(C.inverse_kinematics(veh, C.attitude(C.full(veh, eta_r)), C.full(veh, e)))


def feedforward_force(veh: Vehicle, eta_r, nu_d_r):
    """D(nu_d) nu_d + g(eta) of the nominal model on the free DOFs."""
    nu_d, eta = C.full(veh, nu_d_r), C.full(veh, eta_r)
    damp = C.damping_force(C.entries(veh.D_L), [veh.d_quad[i] for i in range(6)], nu_d)
    g = C.restoring(veh.W, veh.B_f, [veh.r_G[i] for i in range(3)], [veh.r_B[i] for i in range(3)],
                    C.attitude(eta))
    return C.stack(C.free(veh, [C.add(a, b) for a, b in zip(damp, g)]), eta_r[0])


def prepare_pid(veh: Vehicle, ctrl: PID) -> PID:
    """Factor B_r^-1 once (the compiled step never inverts a matrix)."""
    return ctrl.replace(Binv=jnp.linalg.inv(veh.B_r))


# --------------------------------------------------------------------------- the default rule
def linear_model(veh: Vehicle, speed: float):
    """(m, d, k) per free DOF of the decoupled linearised model m s^2 + d s + k (docs/control.md).

    m_i = M_ii (rigid body + added mass); d_i = D_L,ii + 2 d_quad,i |u0| for surge at the linearisation
    speed u0 = ``speed``, D_L,ii for the other DOFs (linearised at zero speed); k_i = dg_i/deta_i at eta = 0,
    the restoring stiffness (pitch and roll: z_G W - z_B B, W (z_G - z_B) when neutrally buoyant; 0 for the
    translations and yaw).
    """
    M = np.asarray(veh.M)
    D_L = np.asarray(veh.D_L)
    dq = np.asarray(veh.d_quad)
    m = np.diag(M).copy()
    d = np.diag(D_L).copy()
    d[0] += 2.0 * dq[0] * abs(float(speed))
    K = np.asarray(jax.jacfwd(lambda e: veh.g(e))(jnp.zeros(6)))
    k = np.diag(K).copy()
    idx = list(veh.free)
    return m[idx], d[idx], k[idx]


def pole_placement(m, d, k, omega):
    """(K_p, K_i, K_d) placing the three poles of m s^3 + (d + K_d) s^2 + (k + K_p) s + K_i at -omega:
    K_d = 3 omega m - d, K_p = 3 omega^2 m - k, K_i = omega^3 m (arrays per DOF)."""
    m, d, k, w = (np.asarray(a, float) for a in (m, d, k, omega))
    return 3.0 * w**2 * m - k, w**3 * m, 3.0 * w * m - d
