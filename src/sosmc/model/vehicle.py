"""The vehicle: an immutable pytree of the model's parameters, with its locked-DOF bookkeeping (docs/model.md)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._jax import jnp
from ..errors import ConfigError
from .terms import DOF_NAMES, INPUT_NAMES, coriolis_matrix, damping_matrix, jacobian, restoring, rigid_body_mass

#: the largest size of a number of the model in SI units (a vehicle's body values, a controller's gains): beyond any
#: vessel, and products of a few such stay finite in float64 (1e300 made M's products overflow, or the first step
#: diverge)
MAGNITUDE = 1e15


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



def validate_vehicle(veh: Vehicle) -> None:
    """Check the properties the model and the controllers rely on; raise ConfigError naming the field."""
    M, Mr, Br = (np.asarray(a) for a in _validated_matrices(veh))
    if not np.allclose(M, M.T, atol=1e-9 * np.abs(M).max()):
        raise ConfigError("mass matrix M = M_RB + M_A is not symmetric; check 'added_mass'")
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
    if not np.all(np.isfinite(Br)) or np.linalg.cond(Br) > 1e12:  # a scale-free test: 0.001 I is not singular
        raise ConfigError("'actuation.B' restricted to the free DOFs is singular; every free DOF needs an input")


@jax.jit
def _validated_matrices(veh: Vehicle):
    """M, its free-DOF block and B_r, compiled as one program (op by op, loading a vehicle took a second)."""
    return veh.M, veh.reduce_matrix(veh.M), veh.B_r
