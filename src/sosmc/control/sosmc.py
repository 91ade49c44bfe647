"""Energy sub-optimal SMC: one steepest-descent step on the Hamiltonian (paper §3.2, Eq. 20-26; SPEC §6)."""

from __future__ import annotations

import jax

from ..model import _components as C
from .._jax import jnp
from ..sim.integrators import rk4
from ..model.plant import nominal_derivative
from ..model.reference import Reference, reference_point
from ..model.vehicle import Vehicle
from .smc import Controller, smc_force


def hamiltonian(veh: Vehicle, ctrl: Controller, x, f, P, x_d):
    """H = 1/2 f'Uf + 1/2 (x - x_d)'Q(x - x_d) + P' F(x, f), F with the smoothed drag D_mod (Eq. 22)."""
    e = x - x_d
    return 0.5 * f @ ctrl.U @ f + 0.5 * e @ ctrl.Q @ e + P @ nominal_derivative(veh, x, f, smooth=True)


def hamiltonian_gradient(veh: Vehicle, ctrl: Controller, f, P):
    """dH/df = U f + B' M^-T P1 (Eq. 25); ``ctrl`` must come from ``prepare`` (it holds M_r^-1)."""
    n = veh.n_free
    Minv_T_P1 = C.mv(ctrl.Minv.T, C.comps(P[:n]))
    return C.stack(C.vadd(C.mv(ctrl.U, C.comps(f)), C.mv(veh.B_r.T, Minv_T_P1)), f[0])


def costate_rhs(veh: Vehicle, ctrl: Controller, x, x_d, P):
    """P' = -dH/dx = -Q (x - x_d) - (dF/dx)' P with f held fixed (Eq. 24); (dF/dx)' P by reverse-mode AD.

    F is affine in f with a constant input matrix, so dF/dx does not depend on f.
    """
    f0 = jnp.zeros(veh.B.shape[1])
    _, vjp = jax.vjp(lambda y: nominal_derivative(veh, y, f0, smooth=True), x)
    return -C.stack(C.mv(ctrl.Q, C.comps(x - x_d)), x[0]) - vjp(P)[0]


def sosmc_force(f_smc, grad, delta):
    """f_SOSMC = f_SMC - delta (.) dH/df (Eq. 26)."""
    return f_smc - delta * grad


def rk4_step(fun, t, y, h):
    """One classical Runge-Kutta step of y' = fun(t, y) (:func:`sosmc.sim.integrators.rk4`)."""
    t = jnp.asarray(t, dtype=float)
    return rk4(lambda yy, tt: fun(tt, yy), y, h, (t, t + 0.5 * h, t + h))


def prediction_steps(ctrl: Controller) -> int:
    """K = T_h / prediction_dt, the number of prediction steps of the receding costate."""
    return max(1, int(round(ctrl.horizon / ctrl.prediction_dt)))


def receding_costate(veh: Vehicle, ctrl: Controller, ref: Reference, x, t, ahead=None):
    """P(t) from the boundary condition P(t + T_h) = 0 (SPEC §6, ``receding``).

    Predicts the nominal closed loop under SMC over [t, t + T_h] with RK4 at
    ``prediction_dt``, then integrates the costate equation (Eq. 24) backward from
    P(t + T_h) = 0 with Heun's method on the predicted grid. ``ahead(k)``, if given, is the
    reference at t + k prediction_dt (e.g. read from a table); otherwise it is evaluated.
    """
    hp = ctrl.prediction_dt
    K = prediction_steps(ctrl)
    if ahead is None:
        ahead = lambda k: reference_point(veh, ref, t + k * hp)  # noqa: E731

    def forward(y, k):
        tk = t + k * hp
        rp = ahead(k)
        f = smc_force(veh, ctrl, y, rp).f
        y_next = rk4_step(lambda s, z: nominal_derivative(veh, z, f), tk, y, hp)
        return y_next, (y, rp.x)

    y_end, (ys, xds) = jax.lax.scan(forward, x, jnp.arange(K))
    ys = jnp.concatenate([ys, y_end[None]], axis=0)
    xds = jnp.concatenate([xds, ahead(K).x[None]], axis=0)

    def backward(P, k):
        # dP/d(-t) = -P' : step from node k+1 back to node k
        g1 = -costate_rhs(veh, ctrl, ys[k + 1], xds[k + 1], P)
        g0 = -costate_rhs(veh, ctrl, ys[k], xds[k], P + hp * g1)
        return P + 0.5 * hp * (g1 + g0), None

    P0, _ = jax.lax.scan(backward, jnp.zeros_like(x), jnp.arange(K - 1, -1, -1))
    return P0
