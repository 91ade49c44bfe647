"""The 6-DOF Fossen model terms in readable matrix form (docs/model.md): M_RB, C(nu), D(nu), g(eta), J(eta).

One function per textbook symbol, after Fossen's *Handbook of Marine Craft Hydrodynamics
and Motion Control* (2011), cited as (Fossen Eq. N); the paper's Eq. 1-2 combine them as
M nu' + C(nu) nu + D(nu) nu + g(eta) = B f,  eta' = J(eta) nu. The compiled loop uses the
component form of :mod:`sosmc.model._components`; the tests hold the two together.

Units: SI throughout (kg, m, s, N, N m, rad).
"""

from __future__ import annotations

from .._jax import jnp

DOF_NAMES = ("surge", "sway", "heave", "roll", "pitch", "yaw")
INPUT_NAMES = ("X", "Y", "Z", "K", "M", "N")
NU_NAMES = ("u", "v", "w", "p", "q", "r")
ETA_NAMES = ("x", "y", "z", "phi", "theta", "psi")
NU_UNITS = ("m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s")
ETA_UNITS = ("m", "m", "m", "rad", "rad", "rad")
INPUT_UNITS = ("N", "N", "N", "N m", "N m", "N m")


# --------------------------------------------------------------------------- kinematics
def skew(a):
    """Cross-product matrix S(a), S(a) b = a x b (Fossen Eq. 2.10)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    z = jnp.zeros_like(a1)
    return jnp.stack(
        [jnp.stack([z, -a3, a2], -1), jnp.stack([a3, z, -a1], -1), jnp.stack([-a2, a1, z], -1)], -2
    )


def rotation(phi, theta, psi):
    """ZYX rotation R(Theta) from body to NED (Fossen Eq. 2.18)."""
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, sth = jnp.cos(theta), jnp.sin(theta)
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    return jnp.array(
        [
            [cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth],
            [spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi],
            [-sth, cth * sphi, cth * cphi],
        ]
    )


def euler_rate_transform(phi, theta):
    """T(Theta) mapping body rates to ZYX Euler-angle rates (Fossen Eq. 2.29); singular at theta = +-90 deg."""
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, tth = jnp.cos(theta), jnp.tan(theta)
    return jnp.array(
        [[1.0, sphi * tth, cphi * tth], [0.0, cphi, -sphi], [0.0, sphi / cth, cphi / cth]]
    )


def jacobian(eta):
    """J(eta) = diag(R(Theta), T(Theta)), the kinematic transformation of Eq. 2."""
    R = rotation(eta[3], eta[4], eta[5])
    T = euler_rate_transform(eta[3], eta[4])
    Z = jnp.zeros((3, 3))
    return jnp.block([[R, Z], [Z, T]])


def kinematics(eta, nu):
    """eta' = J(eta) nu (Eq. 2) as two products, without forming the 6x6 matrix."""
    R = rotation(eta[3], eta[4], eta[5])
    phi, theta = eta[3], eta[4]
    p, q, r = nu[3], nu[4], nu[5]
    cphi, sphi, cth, tth = jnp.cos(phi), jnp.sin(phi), jnp.cos(theta), jnp.tan(theta)
    rates = jnp.stack(
        [p + (sphi * q + cphi * r) * tth, cphi * q - sphi * r, (sphi * q + cphi * r) / cth]
    )
    return jnp.concatenate([R @ nu[:3], rates])


# --------------------------------------------------------------------------- kinetics
def rigid_body_mass(mass, r_G, inertia):
    """M_RB about the body origin (Fossen Eq. 3.44); ``inertia`` is I_o, about the origin."""
    mS = mass * skew(r_G)
    return jnp.block([[mass * jnp.eye(3), -mS], [mS, inertia]])


def coriolis_matrix(N, nu):
    """Skew-symmetric Coriolis-centripetal matrix C_N(nu) of a symmetric mass matrix N (Fossen Eq. 3.46, 6.43).

    Applied to N = M_RB + M_A this is C(nu) = C_RB(nu) + C_A(nu), because the
    parametrisation is linear in N.
    """
    a1 = N[:3, :3] @ nu[:3] + N[:3, 3:] @ nu[3:]
    a2 = N[3:, :3] @ nu[:3] + N[3:, 3:] @ nu[3:]
    Z = jnp.zeros((3, 3))
    return jnp.block([[Z, -skew(a1)], [-skew(a1), -skew(a2)]])


def coriolis_force(N, nu):
    """C_N(nu) nu as cross products: [nu2 x a1; nu1 x a1 + nu2 x a2] (no 6x6 matrix formed)."""
    nu1, nu2 = nu[:3], nu[3:]
    a1 = N[:3, :3] @ nu1 + N[:3, 3:] @ nu2
    a2 = N[3:, :3] @ nu1 + N[3:, 3:] @ nu2
    return jnp.concatenate([jnp.cross(nu2, a1), jnp.cross(nu1, a1) + jnp.cross(nu2, a2)])


def damping_matrix(D_L, d_quad, nu, smooth: bool = False):
    """D(nu) = D_L + diag(d_i |nu_i|) (docs/model.md); ``smooth`` gives the paper's D_mod, |nu_i| -> nu_i tanh(nu_i)."""
    mag = nu * jnp.tanh(nu) if smooth else jnp.abs(nu)
    return D_L + jnp.diag(d_quad * mag)


def damping_force(D_L, d_quad, nu, smooth: bool = False):
    """D(nu) nu without forming the diagonal matrix."""
    mag = nu * jnp.tanh(nu) if smooth else jnp.abs(nu)
    return D_L @ nu + d_quad * mag * nu


def restoring(W, B_f, r_G, r_B, eta):
    """Restoring forces g(eta) of weight W at r_G and buoyancy B_f at r_B (Fossen Eq. 4.6)."""
    phi, theta = eta[3], eta[4]
    sphi, cphi, sth, cth = jnp.sin(phi), jnp.cos(phi), jnp.sin(theta), jnp.cos(theta)
    xg, yg, zg = r_G[0], r_G[1], r_G[2]
    xb, yb, zb = r_B[0], r_B[1], r_B[2]
    return jnp.stack(
        [
            (W - B_f) * sth,
            -(W - B_f) * cth * sphi,
            -(W - B_f) * cth * cphi,
            -(yg * W - yb * B_f) * cth * cphi + (zg * W - zb * B_f) * cth * sphi,
            (zg * W - zb * B_f) * sth + (xg * W - xb * B_f) * cth * cphi,
            -(xg * W - xb * B_f) * cth * sphi - (yg * W - yb * B_f) * sth,
        ]
    )
