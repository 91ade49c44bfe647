"""The simulated plant: the vehicle plus a parametric uncertainty the controller does not know (docs/uncertainty.md).

The plant's state is the free-DOF part of x = [nu; eta] (docs/model.md: locked DOFs
stay 0 and their rows and columns are removed). The named sets are read by
:mod:`sosmc.io.uncertainty`.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._jax import jnp
from . import _components as C
from . import elementary
from .terms import coriolis_force, damping_force, restoring
from .vehicle import Vehicle

UNCERTAINTY_KINDS = ("none", "reference", "table2", "random")


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """Deviations of the plant from the nominal vehicle (a JAX pytree; all zeros = nominal).

    Time-varying terms are scaled by e(t) = amplitude |sin(frequency t)|:
    ``payload`` (6, added to diag M), ``d_mass`` (kg), ``d_r_G`` (3, m), ``d_inertia`` (3),
    ``d_added_mass`` (6, diagonal of M_A). Constant terms: ``d_quad`` (6, extra quadratic
    drag), ``d_restoring`` (N m, extra metacentric moment), ``d_coriolis`` (6x6x6 tensor T,
    Delta C(nu)_ij = sum_k T_ijk nu_k).

    Static: ``coriolis_terms``, the (i, j, k) entries of T that may be non-zero (``None``: any).
    The plant then sums Delta C(nu) nu over those terms only (about 30 for the paper's set,
    instead of a dense 6x6x6 contraction). ``replace(d_coriolis=...)`` resets it to ``None``.
    """

    amplitude: jax.Array
    frequency: jax.Array
    payload: jax.Array
    d_mass: jax.Array
    d_r_G: jax.Array
    d_inertia: jax.Array
    d_added_mass: jax.Array
    d_quad: jax.Array
    d_restoring: jax.Array
    d_coriolis: jax.Array
    coriolis_terms: tuple[tuple[int, int, int], ...] | None = dataclasses.field(default=None, metadata=dict(static=True))

    @staticmethod
    def zero() -> "Uncertainty":
        z = lambda *s: jnp.zeros(s)  # noqa: E731
        return Uncertainty(
            amplitude=jnp.asarray(1.0), frequency=jnp.asarray(1.0), payload=z(6), d_mass=jnp.asarray(0.0),
            d_r_G=z(3), d_inertia=z(3), d_added_mass=z(6), d_quad=z(6), d_restoring=jnp.asarray(0.0),
            d_coriolis=z(6, 6, 6), coriolis_terms=(),
        )

    def replace(self, **changes) -> "Uncertainty":
        if "d_coriolis" in changes and "coriolis_terms" not in changes:
            changes["coriolis_terms"] = None
        return dataclasses.replace(self, **changes)

    def __add__(self, other: "Uncertainty") -> "Uncertainty":
        """Combine two deviation sets (amplitude and frequency taken from ``self``)."""
        summed = {name: getattr(self, name) + getattr(other, name) for name in _DATA_FIELDS}
        terms = None
        if self.coriolis_terms is not None and other.coriolis_terms is not None:
            terms = tuple(sorted(set(self.coriolis_terms) | set(other.coriolis_terms)))
        return Uncertainty(**summed, coriolis_terms=terms).replace(amplitude=self.amplitude, frequency=self.frequency)


_DATA_FIELDS = [f.name for f in dataclasses.fields(Uncertainty) if f.name != "coriolis_terms"]
jax.tree_util.register_dataclass(Uncertainty, data_fields=_DATA_FIELDS, meta_fields=["coriolis_terms"])


def with_common_pattern(uncs: list) -> list:
    """The same deviation sets, each with the union of their Delta C patterns, so they stack into one batch."""
    if not uncs or not all(isinstance(u, Uncertainty) for u in uncs):
        return list(uncs)
    patterns = [u.coriolis_terms for u in uncs]
    common = None if any(p is None for p in patterns) else tuple(sorted(set().union(*patterns)))
    return [dataclasses.replace(u, coriolis_terms=common) for u in uncs]


def coriolis_terms_of(T) -> tuple[tuple[int, int, int], ...]:
    """The (i, j, k) indices of the non-zero entries of a concrete 6x6x6 tensor."""
    return tuple(tuple(int(a) for a in idx) for idx in zip(*np.nonzero(np.asarray(T))))


def coriolis_force_deviation(unc: Uncertainty, nu: list) -> list:
    """Delta C(nu) nu, component i = sum_jk T_ijk nu_k nu_j (docs/uncertainty.md); ``nu`` as 6 components."""
    if unc.coriolis_terms is None:
        vec = C.stack(nu, unc.d_coriolis[0, 0, 0])
        return list(jnp.einsum("ijk,k...,j...->i...", unc.d_coriolis, vec, vec))
    out: list = [0.0] * 6
    for i, j, k in unc.coriolis_terms:
        out[i] = C.add(out[i], C.mul(C.at(unc.d_coriolis, i, j, k), nu[k], nu[j]))
    return out


# --------------------------------------------------------------------------- plant equations
def excitation(unc: Uncertainty, t):
    """e(t) = amplitude |sin(frequency t)| (docs/uncertainty.md; Fig. 3's payload profile)."""
    return unc.amplitude * jnp.abs(elementary.sin(unc.frequency * t))


def nominal_forces(veh: Vehicle, nu, eta, smooth: bool = False):
    """n(nu, eta) = C(nu) nu + D(nu) nu + g(eta) of the nominal model (full 6-vectors, matrix form).

    ``smooth`` replaces D by the paper's D_mod (|nu_i| -> nu_i tanh nu_i).
    """
    return (
        coriolis_force(veh.M, nu)
        + damping_force(veh.D_L, veh.d_quad, nu, smooth)
        + restoring(veh.W, veh.B_f, veh.r_G, veh.r_B, eta)
    )


def plant_terms(veh: Vehicle, unc: Uncertainty, t, nu: list, att: C.Attitude, nu_c: list | None = None) -> C.Terms:
    """M(t) and n(nu, eta, t) of the true plant (docs/uncertainty.md), in component form (:mod:`sosmc.model._components`).

    M_c = M_RB(m + dm e, r_G + dr_G e, I_o + dI e) + M_A + dM_A e; M = M_c + payload e;
    n = C_{M_c}(nu) nu + Delta C(nu) nu + (D_L + diag((d + dd) |nu|)) nu + g(W + dm e g0, r_G + dr_G e)
    + the extra metacentric moment, with e = e(t). In a current ``nu_c`` (body frame, 6 components) the
    hydrodynamic terms act on nu - nu_c (:func:`sosmc.model._components.mass_and_forces`).
    """
    e = excitation(unc, t)
    at = C.at
    m, r_G, I_o, M_A = deviated_body(veh, unc, e)
    d_quad = [at(veh.d_quad, i) + at(unc.d_quad, i) for i in range(6)]
    W = veh.W + unc.d_mass * e * veh.g0
    M_c, (coriolis, damping, g_eta) = C.mass_and_forces(veh, nu, att, m=m, r_G=r_G, I_o=I_o, M_A=M_A,
                                                          d_quad=d_quad, W=W, nu_c=nu_c)
    sphi, sth, cth = att.sphi, att.sth, att.cth
    extra = [0.0, 0.0, 0.0, C.mul(unc.d_restoring, cth, sphi), C.mul(unc.d_restoring, sth), 0.0]
    n = [C.add(*terms) for terms in zip(coriolis, coriolis_force_deviation(unc, nu), damping, g_eta, extra)]
    return C.reduced(veh, with_payload(unc, M_c, e), n)


def deviated_body(veh: Vehicle, unc: Uncertainty, e):
    """m + dm e, r_G + dr_G e, I_o + diag(dI) e and M_A + diag(dM_A) e at the excitation e (component lists)."""
    at = C.at
    m = veh.mass + unc.d_mass * e
    r_G = [at(veh.r_G, i) + at(unc.d_r_G, i) * e for i in range(3)]
    I_o = [[at(veh.inertia, i, j) + (at(unc.d_inertia, i) * e if i == j else 0.0) for j in range(3)] for i in range(3)]
    M_A = [[at(veh.M_A, i, j) + (at(unc.d_added_mass, i) * e if i == j else 0.0) for j in range(6)] for i in range(6)]
    return m, r_G, I_o, M_A


def with_payload(unc: Uncertainty, M_c: list, e) -> list:
    """M = M_c + diag(payload) e."""
    return [[C.add(M_c[i][j], C.at(unc.payload, i) * e if i == j else 0.0) for j in range(6)] for i in range(6)]


def plant_mass(veh: Vehicle, unc: Uncertainty, e):
    """The true plant's mass matrix M (6 x 6, all DOFs) at the excitation e: M_RB of the deviated body, plus M_A
    and the payload (docs/uncertainty.md)."""
    _, M_c = C.body_mass(*deviated_body(veh, unc, e))
    return jnp.stack([jnp.stack([jnp.asarray(v, dtype=float) for v in row]) for row in with_payload(unc, M_c, e)])


def plant_derivative(veh: Vehicle, unc: Uncertainty, t, x, f, *, v_c=None, tau=None):
    """State derivative x' of the true plant (Eq. 1-2 with the deviations of ``unc``), free DOFs only.

    ``v_c`` (3, m/s): an NED current (docs/realism.md); ``tau`` (6): the generalized force the thrusters
    deliver, applied instead of B f.
    """
    nf = veh.n_free
    nu, att = C.full(veh, x[:nf]), C.attitude(C.full(veh, x[nf:]))
    nu_c = None if v_c is None else C.body_current(att, v_c)
    return C.derivative(veh, plant_terms(veh, unc, t, nu, att, nu_c), nu, att, f, x[0], tau)


def nominal_derivative(veh: Vehicle, x, f, smooth: bool = False, v_c=None):
    """F(x, f): the nominal state equation the controllers assume (Eq. 13, 22), free DOFs only; ``v_c``: in a
    known NED current. ``x``: the state (2n,), or its 2n components as a list (what the costate differentiates)."""
    nf = veh.n_free
    nu, att = C.full(veh, x[:nf]), C.attitude(C.full(veh, x[nf:]))
    nu_c = None if v_c is None else C.body_current(att, v_c)
    return C.derivative(veh, C.nominal_terms(veh, nu, att, smooth, nu_c), nu, att, f, x[0])



@dataclasses.dataclass(frozen=True)
class RandomBounds:
    """Bounds of the ``random`` set: reference coefficients times U[lo, hi], Table 2 deviations times U[-s, s]."""

    reference: Uncertainty
    table2: Uncertainty
    lo: float
    hi: float
    table2_scale: float


jax.tree_util.register_dataclass(RandomBounds, data_fields=["reference", "table2", "lo", "hi", "table2_scale"],
                                 meta_fields=[])


def draw_random(key, bounds: RandomBounds) -> Uncertainty:
    """One plant from the ``random`` set (jit- and vmap-able in ``key``)."""
    ref, t2 = bounds.reference, bounds.table2
    fields = ["payload", "d_quad", "d_restoring", "d_coriolis", "d_mass", "d_r_G", "d_inertia", "d_added_mass"]
    keys = dict(zip(fields, jax.random.split(key, len(fields))))
    out = {}
    for name in ["payload", "d_quad", "d_restoring", "d_coriolis"]:
        base = getattr(ref, name)
        u = jax.random.uniform(keys[name], jnp.shape(base), minval=bounds.lo, maxval=bounds.hi)
        out[name] = base * u
    for name in ["d_mass", "d_r_G", "d_inertia", "d_added_mass"]:
        base = getattr(t2, name)
        s = bounds.table2_scale
        u = jax.random.uniform(keys[name], jnp.shape(base), minval=-s, maxval=s)
        out[name] = base * u
    return Uncertainty(amplitude=jnp.asarray(1.0), frequency=jnp.asarray(1.0), **out,
                       coriolis_terms=ref.coriolis_terms)  # the draw scales the reference entries: same pattern
