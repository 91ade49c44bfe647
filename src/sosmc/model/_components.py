"""The model of docs/model.md and docs/uncertainty.md written component by component, for the compiled loop.

:mod:`sosmc.model.terms` states the Fossen terms in textbook matrix form; this module computes
the same quantities with every vector a list of its 6 components and every matrix a list of
lists. A locked DOF's component is the Python number ``0.0``, so the terms it multiplies
vanish while tracing instead of being computed as zeros. Why: a closed-loop step is a few
thousand floating-point operations, and XLA on the CPU runs it fastest as one fused
elementwise program. Small matrix products, gathers and scatters of the locked-DOF bookkeeping
split it into hundreds of kernels (and a scatter keeps XLA from compiling the whole loop as
one function, see :mod:`sosmc._jax`); under ``vmap`` the component form is a set of loops
over the runs. The tests check every function here against its matrix form.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np
from jax import lax

from .._jax import jnp
from . import elementary as E


# --------------------------------------------------------------------------- static-aware arithmetic
# The arithmetic on traced components calls jax.lax directly where jax.numpy's operator would record the same
# primitive (float64 operands of one shape, or one a Python float): tracing it through the operators cost a
# third of tracing a closed loop. Anything else (NumPy arrays, mixed shapes or dtypes) takes the operator.
_F64 = np.dtype("float64")


def _zero(a) -> bool:
    return isinstance(a, float) and a == 0.0


def _direct(a, b) -> bool:
    """Whether a op b may be recorded with jax.lax: JAX float64 arrays of one shape and weak type (else jax.numpy
    records a conversion first), or one of them a Python float."""
    fa, fb = type(a) is float, type(b) is float
    ja = not fa and isinstance(a, jax.Array) and a.dtype == _F64
    jb = not fb and isinstance(b, jax.Array) and b.dtype == _F64
    return (ja and jb and a.shape == b.shape and a.weak_type == b.weak_type) or (ja and fb) or (fa and jb)


def _times(a, b):
    return lax.mul(a, b) if _direct(a, b) else a * b


def _plus(a, b):
    return lax.add(a, b) if _direct(a, b) else a + b


def at(A, *idx):
    """A[i, j, ...] for static non-negative indices: for a JAX array, the static slice and squeeze that
    jax.numpy's indexing records, without its index analysis (anything else, a list or a NumPy array, indexed
    as itself)."""
    if not isinstance(A, jax.Array):
        for i in idx:
            A = A[i]
        return A
    k, shape = len(idx), A.shape
    start = tuple(idx) + (0,) * (len(shape) - k)
    limit = tuple(i + 1 for i in idx) + tuple(shape[k:])
    part = A if not any(start) and limit == tuple(shape) else lax.slice(A, start, limit)
    return lax.squeeze(part, tuple(range(k)))


def mul(*factors):
    """Product that stays the Python 0.0 when a factor is a static zero (and skips static ones)."""
    out = 1.0
    for f in factors:
        if _zero(f):
            return 0.0
        if isinstance(f, float) and f == 1.0:
            continue
        out = f if isinstance(out, float) and out == 1.0 else _times(out, f)
    return out


def add(*terms):
    """Sum that drops static zeros (``0.0`` if every term is one)."""
    out = 0.0
    for t in terms:
        if _zero(t):
            continue
        out = t if _zero(out) else _plus(out, t)
    return out


def neg(a):
    if _zero(a):
        return 0.0
    return lax.neg(a) if isinstance(a, jax.Array) and a.dtype == _F64 else -a


def sub(a, b):
    return add(a, neg(b))


def sincos(a):
    return (math.sin(a), math.cos(a)) if isinstance(a, float) else E.sincos(a)


def absolute(a):
    return abs(a) if isinstance(a, float) else jnp.abs(a)


def tanh(a):
    return math.tanh(a) if isinstance(a, float) else E.tanh(a)


def tanh_all(values: list) -> list:
    """tanh of each component, the traced ones in one call (elementary.tanh_each: one branch for them all)."""
    traced = iter(E.tanh_each(*(v for v in values if not isinstance(v, float))))
    return [math.tanh(v) if isinstance(v, float) else next(traced) for v in values]


def dot(row, vec):
    """sum_j row_j vec_j."""
    return add(*(mul(r, v) for r, v in zip(row, vec)))


def matvec(A, vec):
    return [dot(row, vec) for row in A]


def comps(v) -> list:
    """An array's components along its first axis (static slices)."""
    return [at(v, i) for i in range(v.shape[0])]


def mv(M, vec: list) -> list:
    """M vec for a matrix array M (its entries read by static index: no dot kernel)."""
    return [dot([at(M, i, j) for j in range(M.shape[1])], vec) for i in range(M.shape[0])]


def vadd(a: list, b: list) -> list:
    return [add(p, q) for p, q in zip(a, b)]


def vsub(a: list, b: list) -> list:
    return [sub(p, q) for p, q in zip(a, b)]


def cross(a, b):
    """a x b of two 3-vectors (Fossen Eq. 2.10)."""
    return [sub(mul(a[1], b[2]), mul(a[2], b[1])), sub(mul(a[2], b[0]), mul(a[0], b[2])),
            sub(mul(a[0], b[1]), mul(a[1], b[0]))]


# --------------------------------------------------------------------------- free-DOF bookkeeping
def full(veh, v_r) -> list:
    """A free-DOF vector (n, ...) as the 6 components of the full vector (static 0.0 at locked DOFs)."""
    pos = {d: k for k, d in enumerate(veh.free)}
    return [at(v_r, pos[d]) if d in pos else 0.0 for d in range(6)]


def free(veh, v: list) -> list:
    """The free-DOF components of a full 6-vector."""
    return [v[d] for d in veh.free]


def stack(components: list, like):
    """A list of components as an array (n, ...); static components are broadcast to ``like``'s shape."""
    z = jnp.zeros_like(like)
    return jnp.stack([z + c if isinstance(c, float) else c for c in components])


def entries(A, rows=range(6), cols=range(6)) -> list:
    """A matrix array as a list of lists of its entries (static indices: slices, no gather)."""
    return [[at(A, i, j) for j in cols] for i in rows]


def solve_spd(A: list, b: list) -> list:
    """Solve A x = b, A small symmetric positive definite (Gaussian elimination without pivoting)."""
    n = len(b)
    A = [list(row) for row in A]
    b = list(b)
    for k in range(n):
        inv = 1.0 / A[k][k]
        for i in range(k + 1, n):
            factor = mul(A[i][k], inv)
            for j in range(k + 1, n):
                A[i][j] = sub(A[i][j], mul(factor, A[k][j]))
            b[i] = sub(b[i], mul(factor, b[k]))
    x: list = [None] * n
    for i in reversed(range(n)):
        acc = b[i]
        for j in range(i + 1, n):
            acc = sub(acc, mul(A[i][j], x[j]))
        x[i] = acc / A[i][i]
    return x


def solve_small(A: list, b: list) -> list:
    """Solve A x = b for n <= 3 by Cramer's rule (no pivoting needed, any non-singular A)."""
    n = len(b)
    if n == 0:
        return []
    if n == 1:
        return [b[0] / A[0][0]]
    if n == 2:
        det = sub(mul(A[0][0], A[1][1]), mul(A[0][1], A[1][0]))
        return [sub(mul(A[1][1], b[0]), mul(A[0][1], b[1])) / det, sub(mul(A[0][0], b[1]), mul(A[1][0], b[0])) / det]
    if n != 3:
        raise ValueError("solve_small handles at most 3 unknowns")

    def det3(M):
        return add(mul(M[0][0], sub(mul(M[1][1], M[2][2]), mul(M[1][2], M[2][1]))),
                   neg(mul(M[0][1], sub(mul(M[1][0], M[2][2]), mul(M[1][2], M[2][0])))),
                   mul(M[0][2], sub(mul(M[1][0], M[2][1]), mul(M[1][1], M[2][0]))))

    det = det3(A)
    cols = [[[b[i] if j == k else A[i][j] for j in range(3)] for i in range(3)] for k in range(3)]
    return [det3(M) / det for M in cols]


# --------------------------------------------------------------------------- the attitude
class Attitude(NamedTuple):
    """sin and cos of the Euler angles phi, theta, psi and tan(theta), each computed once per evaluation of the
    model and shared by its terms (a locked angle's are the static numbers 0.0 and 1.0)."""

    sphi: object
    cphi: object
    sth: object
    cth: object
    spsi: object
    cpsi: object
    tth: object


def attitude(eta: list) -> Attitude:
    """The :class:`Attitude` of a pose ``eta`` (6 components)."""
    (sphi, cphi), (sth, cth), (spsi, cpsi) = (sincos(a) for a in eta[3:])
    tth = math.tan(eta[4]) if isinstance(eta[4], float) else sth / cth  # elementary.tan's quotient
    return Attitude(sphi, cphi, sth, cth, spsi, cpsi, tth)


# --------------------------------------------------------------------------- the Fossen terms
def rigid_body_mass(m, r_G: list, I_o: list) -> list:
    """M_RB about the body origin (Fossen Eq. 3.44) as a 6x6 list; ``I_o`` a 3x3 list."""
    S = [[0.0, neg(r_G[2]), r_G[1]], [r_G[2], 0.0, neg(r_G[0])], [neg(r_G[1]), r_G[0], 0.0]]
    M = [[0.0] * 6 for _ in range(6)]
    for i in range(3):
        M[i][i] = m
        for j in range(3):
            M[i][j + 3] = neg(mul(m, S[i][j]))
            M[i + 3][j] = mul(m, S[i][j])
            M[i + 3][j + 3] = I_o[i][j]
    return M


def coriolis_force(M: list, nu: list) -> list:
    """C(nu) nu of the mass matrix M as cross products: [nu2 x a1; nu1 x a1 + nu2 x a2], a = M nu (Fossen Eq. 6.43)."""
    a = matvec(M, nu)
    top = cross(nu[3:], a[:3])
    bottom = [add(p, q) for p, q in zip(cross(nu[:3], a[:3]), cross(nu[3:], a[3:]))]
    return top + bottom


def damping_force(D_L: list, d_quad: list, nu: list, smooth: bool = False) -> list:
    """D(nu) nu = D_L nu + d_i |nu_i| nu_i; ``smooth``: the paper's D_mod, |nu_i| -> nu_i tanh nu_i."""
    mag = [mul(v, t) for v, t in zip(nu, tanh_all(nu))] if smooth else [absolute(v) for v in nu]
    return [add(dot(D_L[i], nu), mul(d_quad[i], mag[i], nu[i])) for i in range(6)]


def restoring(W, B_f, r_G: list, r_B: list, att: Attitude) -> list:
    """g(eta) of weight W at r_G and buoyancy B_f at r_B (Fossen Eq. 4.6), at the attitude ``att``."""
    sphi, cphi, sth, cth = att.sphi, att.cphi, att.sth, att.cth
    net = sub(W, B_f)
    mx, my, mz = (sub(mul(r_G[i], W), mul(r_B[i], B_f)) for i in range(3))
    return [
        mul(net, sth),
        neg(mul(net, cth, sphi)),
        neg(mul(net, cth, cphi)),
        add(neg(mul(my, cth, cphi)), mul(mz, cth, sphi)),
        add(mul(mz, sth), mul(mx, cth, cphi)),
        sub(neg(mul(mx, cth, sphi)), mul(my, sth)),
    ]


def rotation(att: Attitude) -> list:
    """R(Theta), body to NED, ZYX convention (Fossen Eq. 2.18), as a 3x3 list."""
    sphi, cphi, sth, cth, spsi, cpsi = att[:6]
    return [
        [mul(cpsi, cth), add(neg(mul(spsi, cphi)), mul(cpsi, sth, sphi)), add(mul(spsi, sphi), mul(cpsi, cphi, sth))],
        [mul(spsi, cth), add(mul(cpsi, cphi), mul(sphi, sth, spsi)), add(neg(mul(cpsi, sphi)), mul(sth, spsi, cphi))],
        [neg(sth), mul(cth, sphi), mul(cth, cphi)],
    ]


def rate_transform(att: Attitude) -> list:
    """T(Theta), body rates to Euler-angle rates (Fossen Eq. 2.29), as a 3x3 list."""
    sphi, cphi, cth, tth = att.sphi, att.cphi, att.cth, att.tth
    return [[1.0, mul(sphi, tth), mul(cphi, tth)], [0.0, cphi, neg(sphi)], [0.0, sphi / cth, cphi / cth]]


def inverse_kinematics(veh, att: Attitude, eta_dot: list) -> list:
    """nu on the free DOFs with J_r(eta) nu = eta' on the free DOFs (Eq. 2; J is block diagonal, R and T)."""
    lin = [d for d in veh.free if d < 3]
    ang = [d - 3 for d in veh.free if d >= 3]
    R, T = rotation(att), rate_transform(att)
    return (solve_small([[R[i][j] for j in lin] for i in lin], [eta_dot[i] for i in lin])
            + solve_small([[T[i][j] for j in ang] for i in ang], [eta_dot[i + 3] for i in ang]))


def kinematics(att: Attitude, nu: list) -> list:
    """eta' = J(eta) nu (Eq. 2) at the attitude ``att``: R(Theta) nu_1 (Fossen Eq. 2.18) and T(Theta) nu_2 (Eq. 2.29)."""
    sphi, cphi, cth, tth = att.sphi, att.cphi, att.cth, att.tth
    R = rotation(att)
    p, q, r = nu[3:]
    turn = add(mul(sphi, q), mul(cphi, r))
    rates = [add(p, mul(turn, tth)), sub(mul(cphi, q), mul(sphi, r)), turn / cth if not _zero(turn) else 0.0]
    return matvec(R, nu[:3]) + rates


# --------------------------------------------------------------------------- the state equations
class Terms(NamedTuple):
    """M (free x free entries) and n(nu, eta) = C nu + D nu + g (free components) of Eq. 1."""

    M: list
    n: list


def body_mass(m, r_G: list, I_o: list, M_A: list):
    """M_RB(m, r_G, I_o) and M_c = M_RB + M_A (6x6 lists)."""
    M_RB = rigid_body_mass(m, r_G, I_o)
    return M_RB, [[add(a, b) for a, b in zip(ra, rb)] for ra, rb in zip(M_RB, M_A)]


def mass_and_forces(veh, nu: list, att: Attitude, *, m, r_G: list, I_o: list, M_A: list, d_quad: list, W,
                    smooth: bool = False, nu_c: list | None = None):
    """M_c = M_RB(m, r_G, I_o) + M_A (6x6) and the force terms [C(nu) nu, D(nu) nu, g(eta)] (6-vectors)
    of Eq. 1 for the given mass properties; the vehicle gives D_L, B_f and r_B.

    With a current ``nu_c`` (body frame, 6 components, docs/realism.md) the hydrodynamic terms act on the
    relative velocity nu_r = nu - nu_c: C_RB(nu) nu + C_A(nu_r) nu_r - M_A nu_c' and D(nu_r) nu_r, where
    nu_c' = [nu_c1 x omega_f; 0] is the rate of an NED-fixed current seen from the turning body, omega_f =
    T(Theta)^-1 Theta' the rate at which the model's frame turns (:func:`frame_rate`).
    """
    M_RB, M = body_mass(m, r_G, I_o, M_A)
    g = restoring(W, veh.B_f, r_G, [at(veh.r_B, i) for i in range(3)], att)
    if nu_c is None:
        return M, [coriolis_force(M, nu), damping_force(entries(veh.D_L), d_quad, nu, smooth), g]
    nu_r = vsub(nu, nu_c)
    nu_c_dot = cross(nu_c[:3], frame_rate(veh, att, nu)) + [0.0, 0.0, 0.0]
    coriolis = vsub(vadd(coriolis_force(M_RB, nu), coriolis_force(M_A, nu_r)), matvec(M_A, nu_c_dot))
    return M, [coriolis, damping_force(entries(veh.D_L), d_quad, nu_r, smooth), g]


def frame_rate(veh, att: Attitude, nu: list) -> list:
    """omega_f = T(Theta)^-1 Theta': the angular velocity of the body frame as the model's attitude moves.

    It is [p, q, r] when every angle is free. A locked angle stays 0 although T(Theta) [p, q, r] would turn
    it (a locked roll holds phi = 0 while phi' = tan(theta) r), so the frame then turns at omega_f, not omega.
    """
    rates = kinematics(att, nu)[3:]
    rates = [rates[i] if i + 3 in veh.free else 0.0 for i in range(3)]
    sphi, cphi, sth, cth = att.sphi, att.cphi, att.sth, att.cth
    return [sub(rates[0], mul(sth, rates[2])), add(mul(cphi, rates[1]), mul(cth, sphi, rates[2])),
            sub(mul(cth, cphi, rates[2]), mul(sphi, rates[1]))]


def body_current(att: Attitude, v_c) -> list:
    """nu_c = [R(Theta)' v_c; 0]: an NED current velocity v_c (3) in body axes, as 6 components."""
    R = rotation(att)
    return [dot([R[j][i] for j in range(3)], [v_c[j] for j in range(3)]) for i in range(3)] + [0.0, 0.0, 0.0]


def reduced(veh, M: list, n: list) -> Terms:
    """The free-DOF rows and columns of a full M and n."""
    fr = veh.free
    return Terms([[M[i][j] for j in fr] for i in fr], [n[i] for i in fr])


def nominal_terms(veh, nu: list, att: Attitude, smooth: bool = False, nu_c: list | None = None) -> Terms:
    """M and n(nu, eta) = C(nu) nu + D(nu) nu + g(eta) of the nominal vehicle (Eq. 1); in a current ``nu_c``
    (body frame) the hydrodynamic terms of :func:`mass_and_forces`."""
    M, forces = mass_and_forces(veh, nu, att, m=veh.mass, r_G=[at(veh.r_G, i) for i in range(3)],
                                I_o=entries(veh.inertia, range(3), range(3)), M_A=entries(veh.M_A),
                                d_quad=[at(veh.d_quad, i) for i in range(6)], W=veh.W, smooth=smooth, nu_c=nu_c)
    return reduced(veh, M, [add(*terms) for terms in zip(*forces)])


def input_force(veh, f) -> list:
    """B f on the free DOFs (Eq. 1)."""
    m = veh.B.shape[1]
    return [dot([at(veh.B, i, j) for j in range(m)], [at(f, j) for j in range(m)]) for i in veh.free]


def derivative(veh, terms: Terms, nu: list, att: Attitude, f, like, tau=None):
    """x' = [M^-1 (B f - n); J(eta) nu] on the free DOFs at velocity ``nu`` (6 components) and attitude ``att``, as
    an array (2n, ...) shaped like ``like``; ``tau`` (6, full DOFs), when given, is the generalized force applied
    instead of B f (the thrusters' delivered force)."""
    applied = input_force(veh, f) if tau is None else [at(tau, i) for i in veh.free]
    nu_dot = solve_spd(terms.M, [sub(b, n) for b, n in zip(applied, terms.n)])
    return stack(nu_dot + free(veh, kinematics(att, nu)), like)
