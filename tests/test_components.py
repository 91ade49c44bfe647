"""The component form of the model (sosmc.components) is the textbook matrix form, term by term."""

import jax
import numpy as np
import pytest

from sosmc.model import _components as C
from sosmc._jax import jnp
from sosmc.model.plant import Uncertainty, excitation, nominal_derivative, plant_derivative
from sosmc.io.uncertainty import named_uncertainty
from sosmc.model.reference import lawnmower_yaw_coefficients, trig_series
from sosmc.model.terms import coriolis_matrix, damping_matrix, euler_rate_transform, jacobian, kinematics, restoring, rigid_body_mass, rotation

rng = np.random.default_rng(11)


def arr(components):
    return np.array([float(c) for c in components])


def test_locked_dofs_are_static_zeros(auv150):
    """Roll is locked on the AUV-150: its components are the Python 0.0, so its terms vanish while tracing."""
    nu = C.full(auv150, jnp.arange(1.0, 6.0))
    assert nu[3] == 0.0 and isinstance(nu[3], float)
    assert C.mul(nu[3], jnp.asarray(5.0)) == 0.0 and isinstance(C.mul(nu[3], jnp.asarray(5.0)), float)
    assert C.add(0.0, 0.0) == 0.0
    np.testing.assert_array_equal(arr(C.free(auv150, nu)), [1, 2, 3, 4, 5])


def test_fossen_terms_match_matrix_form():
    m, r_G, I_o = 490.0, rng.normal(0, 0.05, 3), np.diag([30.0, 250.0, 250.0]) + 1.0
    nu, eta = rng.normal(0, 0.5, 6), rng.normal(0, 0.4, 6)
    M = np.asarray(rigid_body_mass(m, jnp.asarray(r_G), jnp.asarray(I_o))) + np.diag(rng.uniform(1, 50, 6))
    np.testing.assert_allclose(np.array(C.rigid_body_mass(m, list(r_G), I_o.tolist()), dtype=float),
                               np.asarray(rigid_body_mass(m, jnp.asarray(r_G), jnp.asarray(I_o))), rtol=1e-14)
    np.testing.assert_allclose(arr(C.coriolis_force(M.tolist(), list(nu))),
                               np.asarray(coriolis_matrix(jnp.asarray(M), jnp.asarray(nu))) @ nu, rtol=1e-12, atol=1e-12)
    D_L, d = rng.uniform(0, 20, (6, 6)), rng.uniform(0, 50, 6)
    for smooth in (False, True):
        np.testing.assert_allclose(arr(C.damping_force(D_L.tolist(), list(d), list(nu), smooth)),
                                   np.asarray(damping_matrix(jnp.asarray(D_L), jnp.asarray(d), jnp.asarray(nu), smooth)) @ nu,
                                   rtol=1e-12)
    r_B = rng.normal(0, 0.05, 3)
    np.testing.assert_allclose(arr(C.restoring(4800.0, 4810.0, list(r_G), list(r_B), C.attitude(list(eta)))),
                               np.asarray(restoring(4800.0, 4810.0, jnp.asarray(r_G), jnp.asarray(r_B), jnp.asarray(eta))),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.array(C.rotation(C.attitude(list(eta))), dtype=float), np.asarray(rotation(*eta[3:])), rtol=1e-14)
    np.testing.assert_allclose(np.array(C.rate_transform(C.attitude(list(eta))), dtype=float),
                               np.asarray(euler_rate_transform(eta[3], eta[4])), rtol=1e-14)
    np.testing.assert_allclose(arr(C.kinematics(C.attitude(list(eta)), list(nu))), np.asarray(kinematics(jnp.asarray(eta), jnp.asarray(nu))),
                               rtol=1e-13)


def test_inverse_kinematics_inverts_the_reduced_jacobian(auv150):
    eta = np.array([1.0, -2.0, 30.0, 0.0, 0.3, 2.0])  # roll locked: phi = 0
    eta_dot = rng.normal(0, 0.3, 6)
    nu_r = arr(C.inverse_kinematics(auv150, C.attitude(list(eta)), list(eta_dot)))
    J_r = np.asarray(auv150.reduce_matrix(jacobian(jnp.asarray(eta))))
    np.testing.assert_allclose(J_r @ nu_r, eta_dot[list(auv150.free)], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_small_and_spd_solves(n):
    A = rng.normal(size=(n, n)) + 3 * np.eye(n)
    b = rng.normal(size=n)
    np.testing.assert_allclose(arr(C.solve_small(A.tolist(), list(b))), np.linalg.solve(A, b), rtol=1e-12)
    S = A @ A.T + np.eye(n)
    np.testing.assert_allclose(arr(C.solve_spd(S.tolist(), list(b))), np.linalg.solve(S, b), rtol=1e-12)


def matrix_form_plant(veh, unc, t, x, f):
    """The plant of docs/uncertainty.md in matrix form: M(t) nu' = B f - C_c(nu) nu - dC(nu) nu - D_c(nu) nu - g_c(eta) - extra."""
    n = veh.n_free
    nu, eta = veh.expand(x[:n]), veh.expand(x[n:])
    e = excitation(unc, t)
    mass, r_G = veh.mass + unc.d_mass * e, veh.r_G + unc.d_r_G * e
    M_c = rigid_body_mass(mass, r_G, veh.inertia + jnp.diag(unc.d_inertia) * e) + veh.M_A + jnp.diag(unc.d_added_mass) * e
    M = M_c + jnp.diag(unc.payload) * e
    W = veh.W + unc.d_mass * e * veh.g0
    extra = unc.d_restoring * jnp.array([0, 0, 0, jnp.cos(eta[4]) * jnp.sin(eta[3]), jnp.sin(eta[4]), 0])
    forces = (coriolis_matrix(M_c, nu) @ nu + jnp.einsum("ijk,k,j->i", unc.d_coriolis, nu, nu)
              + damping_matrix(veh.D_L, veh.d_quad + unc.d_quad, nu) @ nu + restoring(W, veh.B_f, r_G, veh.r_B, eta) + extra)
    nu_dot = jnp.linalg.solve(veh.reduce_matrix(M), veh.reduce(veh.B @ f - forces))
    return jnp.concatenate([nu_dot, veh.reduce(jacobian(eta) @ nu)])


@pytest.mark.parametrize("kind", ["none", "reference", "table2", "random"])
def test_plant_matches_matrix_form(auv150, kind):
    unc = named_uncertainty(kind, seed=3)
    if kind == "table2":
        unc = unc + named_uncertainty("reference")
    for _ in range(3):
        x, f, t = jnp.asarray(rng.normal(0, 0.3, 10)), jnp.asarray(rng.normal(0, 40, 5)), float(rng.uniform(0, 50))
        want = np.asarray(matrix_form_plant(auv150, unc, t, x, f))
        np.testing.assert_allclose(np.asarray(plant_derivative(auv150, unc, t, x, f)), want, rtol=1e-11, atol=1e-12)
        dense = unc.replace(d_coriolis=unc.d_coriolis)  # no sparsity pattern: the dense contraction
        assert dense.coriolis_terms is None
        np.testing.assert_allclose(np.asarray(plant_derivative(auv150, dense, t, x, f)), want, rtol=1e-11, atol=1e-12)
    smooth = np.asarray(nominal_derivative(auv150, x, f, smooth=True))
    assert not np.allclose(smooth, np.asarray(nominal_derivative(auv150, x, f)))  # D_mod differs from D


def test_coriolis_pattern_is_the_nonzero_entries():
    ref = named_uncertainty("reference")
    assert len(ref.coriolis_terms) == 24  # the 24 linear terms of Delta C (docs/uncertainty.md)
    T = np.asarray(ref.d_coriolis)
    assert all(T[i, j, k] != 0 for i, j, k in ref.coriolis_terms)
    assert np.count_nonzero(T) == len(ref.coriolis_terms)
    assert named_uncertainty("random", seed=1).coriolis_terms == ref.coriolis_terms
    assert (Uncertainty.zero() + ref).coriolis_terms == ref.coriolis_terms


def test_plant_batches_with_vmap(auv150):
    uncs = jax.vmap(lambda s: named_uncertainty("reference").replace(payload=s * jnp.ones(6)))(jnp.arange(3.0))
    x, f = jnp.asarray(rng.normal(0, 0.3, 10)), jnp.asarray(rng.normal(0, 40, 5))
    out = jax.vmap(lambda u: plant_derivative(auv150, u, 1.0, x, f))(uncs)
    for i in range(3):
        one = named_uncertainty("reference").replace(payload=float(i) * jnp.ones(6))
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(plant_derivative(auv150, one, 1.0, x, f)), rtol=1e-14)


@pytest.mark.parametrize("terms", [100, 7, 33])
def test_yaw_series_and_its_derivatives_are_exact_sums(terms):
    """At single instants and over a whole time grid at once (as a reference table is made), for numbers of terms
    that are and are not multiples of the recurrence's unrolling."""
    a = jnp.asarray(lawnmower_yaw_coefficients(terms))
    n = np.arange(1, terms + 1)
    t = np.linspace(0, 200, 101)
    psi = lambda s: trig_series(a, s / 20.0)  # noqa: E731
    d1, d2 = jax.grad(psi), jax.grad(jax.grad(psi))
    w = np.outer(t, n) / 20.0
    exact = (np.sin(w) @ np.asarray(a), np.cos(w) @ (np.asarray(a) * n / 20),
             -np.sin(w) @ (np.asarray(a) * (n / 20) ** 2))
    for fn, want in zip((psi, d1, d2), exact):
        np.testing.assert_allclose(np.asarray(jax.vmap(fn)(jnp.asarray(t))), want, rtol=0, atol=1e-13)
        for tt, v in zip(t[::10], want[::10]):
            assert float(fn(tt)) == pytest.approx(v, abs=1e-13)


def test_plants_with_different_coriolis_patterns_stack_into_one_batch(auv150):
    """A nominal plant (no Delta C terms) and a random one batch together; each run is its own plant."""
    from sosmc.sim.batch import stack

    plants = [named_uncertainty("none"), named_uncertainty("random", seed=1)]
    batch = stack(plants)
    x, f = jnp.asarray(rng.normal(0, 0.3, 10)), jnp.asarray(rng.normal(0, 40, 5))
    out = jax.vmap(lambda u: plant_derivative(auv150, u, 0.7, x, f))(batch)
    for i, u in enumerate(plants):
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(plant_derivative(auv150, u, 0.7, x, f)), rtol=1e-13)
