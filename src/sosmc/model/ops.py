"""The model's small array API for controllers and the loop (Eq. 1-2 on the free DOFs).

Arrays in, arrays out; behind it the component form of :mod:`sosmc.model._components`,
so a compiled closed loop stays one fused elementwise program (no dot kernels, no
gathers or scatters: see that module). Vectors are free-DOF arrays of shape (n, ...).
"""

from __future__ import annotations

from .._jax import jnp
from . import _components as C
from . import elementary


def matvec(A, v):
    """A v for a small matrix array A, entry by entry (no dot kernel)."""
    return C.stack(C.mv(A, C.comps(v)), v[0])


def dot(a, b):
    """a' b of two vectors, entry by entry."""
    return C.dot(C.comps(a), C.comps(b))


def forces(veh, x, smooth: bool = False, v_c=None):
    """n(nu, eta) = C(nu) nu + D(nu) nu + g(eta) of the nominal model on the free DOFs (Eq. 1); ``smooth``: D_mod;
    ``v_c``: in an NED current (3, m/s), the hydrodynamic terms on the relative velocity (docs/realism.md)."""
    n = veh.n_free
    nu, att = C.full(veh, x[:n]), C.attitude(C.full(veh, x[n:]))
    nu_c = None if v_c is None else C.body_current(att, v_c)
    return C.stack(C.nominal_terms(veh, nu, att, smooth, nu_c).n, x[0])


def eta_rate(veh, x):
    """eta' = J(eta) nu on the free DOFs (Eq. 2)."""
    n = veh.n_free
    return C.stack(C.free(veh, C.kinematics(C.attitude(C.full(veh, x[n:])), C.full(veh, x[:n]))), x[0])


def pose_errors(veh, x, eta_d):
    """(|p - p_d| in m, wrapped |psi - psi_d| in rad, |x - x_d| in m) at one instant (docs/metrics.md)."""
    n = veh.n_free
    eta, ref = C.full(veh, x[n:]), C.full(veh, eta_d)
    d = [C.sub(eta[i], ref[i]) for i in range(3)]
    dpsi = C.sub(eta[5], ref[5])
    yaw = elementary.wrapped_abs(dpsi)
    return jnp.sqrt(C.dot(d, d)), yaw, jnp.abs(d[0])


def body_velocity(veh, eta, eta_dot):
    """nu = J_r(eta)^-1 eta' on the free DOFs (Eq. 2 inverted; J is block diagonal, R and T)."""
    return jnp.stack(C.inverse_kinematics(veh, C.attitude(C.full(veh, eta)), C.full(veh, eta_dot)))
