"""The 6-DOF Fossen vehicle model (SPEC §1-2): M, C(nu), D(nu), g(eta), J(eta), B.

One function per textbook equation, after Fossen's *Handbook of Marine Craft
Hydrodynamics and Motion Control* (2011), cited as (Fossen Eq. N); the paper's
Eq. 1-2 combine them as  M nu' + C(nu) nu + D(nu) nu + g(eta) = B f,  eta' = J(eta) nu.

Units: SI throughout (kg, m, s, N, N m, rad).
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

import jax
import numpy as np

from ._jax import jnp
from .config import Table, check_matrix, check_vector, read_toml
from .errors import ConfigError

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
    """D(nu) = D_L + diag(d_i |nu_i|) (SPEC §1); ``smooth`` gives the paper's D_mod, |nu_i| -> nu_i tanh(nu_i)."""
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


# --------------------------------------------------------------------------- the vehicle
@dataclasses.dataclass(frozen=True)
class Vehicle:
    """An immutable vehicle description (a JAX pytree; the static fields are part of its type).

    Array fields (SI units): ``mass`` (kg), ``r_G``/``r_B`` (m, body frame), ``inertia``
    (3x3, kg m^2, about the body origin), ``M_A`` (6x6 added mass, positive definite
    convention, i.e. -X_udot on the diagonal), ``D_L`` (6x6 linear damping), ``d_quad``
    (6 quadratic-drag coefficients), ``W``, ``B_f`` (weight and buoyancy, N), ``g0``
    (m/s^2), ``B`` (6 x m input matrix, tau = B f).
    Static fields: ``name``, ``inputs`` (input names), ``free`` (indices of unlocked DOFs).
    """

    mass: jax.Array
    r_G: jax.Array
    inertia: jax.Array
    M_A: jax.Array
    D_L: jax.Array
    d_quad: jax.Array
    W: jax.Array
    B_f: jax.Array
    r_B: jax.Array
    g0: jax.Array
    B: jax.Array
    name: str = dataclasses.field(default="vehicle", metadata=dict(static=True))
    inputs: tuple[str, ...] = dataclasses.field(default=INPUT_NAMES, metadata=dict(static=True))
    free: tuple[int, ...] = dataclasses.field(default=(0, 1, 2, 3, 4, 5), metadata=dict(static=True))

    # -- Fossen terms of the full 6-DOF model
    @property
    def M_RB(self):
        """Rigid-body mass matrix (Fossen Eq. 3.44)."""
        return rigid_body_mass(self.mass, self.r_G, self.inertia)

    @property
    def M(self):
        """Total mass matrix M = M_RB + M_A (Eq. 1)."""
        return self.M_RB + self.M_A

    def C(self, nu):
        """C(nu) = C_RB(nu) + C_A(nu) (Eq. 1)."""
        return coriolis_matrix(self.M, nu)

    def D(self, nu, smooth: bool = False):
        """D(nu) = D_L + D_Q(nu); ``smooth=True`` is the paper's D_mod."""
        return damping_matrix(self.D_L, self.d_quad, nu, smooth)

    def g(self, eta):
        """Restoring vector g(eta)."""
        return restoring(self.W, self.B_f, self.r_G, self.r_B, eta)

    @staticmethod
    def J(eta):
        """Kinematic transformation J(eta) (Eq. 2)."""
        return jacobian(eta)

    # -- reduced (locked-DOF) bookkeeping
    @property
    def n_free(self) -> int:
        return len(self.free)

    @property
    def locked(self) -> tuple[int, ...]:
        return tuple(i for i in range(6) if i not in self.free)

    def expand(self, v_r):
        """Free-DOF vector (..., n) -> full 6-vector with locked entries 0."""
        out = jnp.zeros(v_r.shape[:-1] + (6,), dtype=v_r.dtype)
        return out.at[..., self.free].set(v_r)

    def reduce(self, v):
        """Full 6-vector -> its free-DOF entries."""
        return v[..., list(self.free)]

    def reduce_matrix(self, A):
        idx = np.array(self.free)
        return A[..., idx[:, None], idx[None, :]]

    @property
    def B_r(self):
        """Input matrix rows of the free DOFs (n_free x m)."""
        return self.B[list(self.free), :]

    def replace(self, **changes) -> "Vehicle":
        return dataclasses.replace(self, **changes)


jax.tree_util.register_dataclass(
    Vehicle,
    data_fields=["mass", "r_G", "inertia", "M_A", "D_L", "d_quad", "W", "B_f", "r_B", "g0", "B"],
    meta_fields=["name", "inputs", "free"],
)


# --------------------------------------------------------------------------- loading
def preset_names() -> list[str]:
    """Names of the vehicle presets shipped with the package."""
    files = resources.files("sosmc") / "presets"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml") and p.name != "uncertainty.toml")


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """Load a vehicle preset by name (e.g. ``"auv150"``) or from a TOML file path, validated."""
    s = str(name_or_path)
    if s.endswith(".toml") or "/" in s or (s not in preset_names() and Path(s).is_file()):
        data = read_toml(s, "vehicle")
        return vehicle_from_dict(data, source=s)
    if s not in preset_names():
        raise ConfigError(
            f"unknown vehicle '{s}'; use one of {', '.join(preset_names())} or a path to a vehicle .toml file"
        )
    path = resources.files("sosmc") / "presets" / f"{s}.toml"
    with resources.as_file(path) as p:
        return vehicle_from_dict(read_toml(p, "vehicle"), source=s)


def _dof_index(name: str, where: str) -> int:
    if name in DOF_NAMES:
        return DOF_NAMES.index(name)
    raise ConfigError(f"'{where}' names unknown degree of freedom '{name}'; use one of {', '.join(DOF_NAMES)}")


def vehicle_from_dict(data: dict, source: str = "vehicle") -> Vehicle:
    """Build and validate a Vehicle from a parsed vehicle TOML document (see presets/auv150.toml)."""
    top = Table(data, "")
    name = top.string("name", Path(source).stem)
    top.string("description", "")

    rb = top.table("rigid_body", required=True)
    mass = rb.number("mass", positive=True)
    r_G = rb.vector("r_G", 3)
    inertia_raw = rb.raw("inertia")
    if isinstance(inertia_raw, list) and inertia_raw and isinstance(inertia_raw[0], list):
        inertia = check_matrix(inertia_raw, "rigid_body.inertia", (3, 3))
    else:
        inertia = np.diag(check_vector(inertia_raw, "rigid_body.inertia", 3, positive=True))
    rb.finish()
    if not np.allclose(inertia, inertia.T):
        raise ConfigError("'rigid_body.inertia' must be symmetric")
    if np.any(np.linalg.eigvalsh(inertia) <= 0):
        raise ConfigError("'rigid_body.inertia' must be positive definite")

    am = top.table("added_mass")
    if am.has("matrix"):
        M_A = am.matrix("matrix", (6, 6))
    else:
        M_A = np.diag(am.vector("diagonal", 6, [0.0] * 6, nonnegative=True))
    am.finish()
    if not np.allclose(M_A, M_A.T, atol=1e-9 * max(1.0, np.abs(M_A).max())):
        raise ConfigError("'added_mass.matrix' must be symmetric")

    dm = top.table("damping")
    if dm.has("linear") and isinstance(dm.data["linear"], list) and dm.data["linear"] and isinstance(dm.data["linear"][0], list):
        D_L = dm.matrix("linear", (6, 6))
    else:
        D_L = np.diag(dm.vector("linear", 6, [0.0] * 6, nonnegative=True))
    d_quad = dm.vector("quadratic", 6, [0.0] * 6, nonnegative=True)
    dm.finish()
    if np.any(np.linalg.eigvalsh(0.5 * (D_L + D_L.T)) < -1e-12):
        raise ConfigError("'damping.linear' must be positive semi-definite (dissipative)")

    rs = top.table("restoring")
    g0 = rs.number("gravity", 9.81, positive=True)
    W = rs.number("weight", mass * g0, nonnegative=True)
    B_f = rs.number("buoyancy", W, nonnegative=True)
    r_B = rs.vector("r_B", 3, [0.0, 0.0, 0.0])
    rs.finish()

    ac = top.table("actuation")
    inputs = ac.raw("inputs", list(INPUT_NAMES))
    if not isinstance(inputs, list) or not all(isinstance(s, str) for s in inputs) or not inputs:
        raise ConfigError("'actuation.inputs' must be a non-empty list of input names")
    if len(set(inputs)) != len(inputs):
        raise ConfigError("'actuation.inputs' has a repeated name")
    locked_names = ac.raw("locked", [])
    if not isinstance(locked_names, list):
        raise ConfigError("'actuation.locked' must be a list of DOF names, e.g. [\"roll\"]")
    locked = sorted({_dof_index(n, "actuation.locked") for n in locked_names})
    free = tuple(i for i in range(6) if i not in locked)
    if ac.has("B"):
        B = ac.matrix("B", (6, len(inputs)))
    else:
        B = np.zeros((6, len(inputs)))
        for j, n in enumerate(inputs):
            if n not in INPUT_NAMES:
                raise ConfigError(
                    f"'actuation.inputs' names '{n}', which is not one of {', '.join(INPUT_NAMES)}; "
                    "give 'actuation.B' explicitly for other inputs"
                )
            B[INPUT_NAMES.index(n), j] = 1.0
    ac.finish()
    top.finish()

    veh = Vehicle(
        mass=jnp.asarray(mass), r_G=jnp.asarray(r_G), inertia=jnp.asarray(inertia), M_A=jnp.asarray(M_A),
        D_L=jnp.asarray(D_L), d_quad=jnp.asarray(d_quad), W=jnp.asarray(W), B_f=jnp.asarray(B_f),
        r_B=jnp.asarray(r_B), g0=jnp.asarray(g0), B=jnp.asarray(B), name=name, inputs=tuple(inputs), free=free,
    )
    validate_vehicle(veh)
    return veh


def validate_vehicle(veh: Vehicle) -> None:
    """Check the properties the model and the controllers rely on; raise ConfigError naming the field."""
    M = np.asarray(veh.M)
    if not np.allclose(M, M.T, atol=1e-9 * np.abs(M).max()):
        raise ConfigError("mass matrix M = M_RB + M_A is not symmetric; check 'added_mass'")
    Mr = np.asarray(veh.reduce_matrix(veh.M))
    if np.any(np.linalg.eigvalsh(Mr) <= 0):
        raise ConfigError(
            "mass matrix M (free DOFs) is not positive definite; check 'rigid_body' and 'added_mass'"
        )
    m = np.asarray(veh.B).shape[1]
    if m != veh.n_free:
        raise ConfigError(
            f"the vehicle has {veh.n_free} free DOFs but {m} inputs; the sliding mode controller needs a "
            "fully actuated vehicle: lock the unactuated DOFs in 'actuation.locked' or add inputs"
        )
    if veh.locked and np.any(np.asarray(veh.B)[list(veh.locked), :] != 0):
        names = ", ".join(DOF_NAMES[i] for i in veh.locked)
        raise ConfigError(f"'actuation.B' has non-zero rows for the locked DOF(s) {names}; zero them or unlock")
    Br = np.asarray(veh.B_r)
    if abs(np.linalg.det(Br)) < 1e-12:
        raise ConfigError("'actuation.B' restricted to the free DOFs is singular; every free DOF needs an input")
