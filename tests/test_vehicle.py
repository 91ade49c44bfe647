"""Physics of the Fossen model (SPEC §1-2)."""

import jax
import numpy as np
import pytest
from scipy.linalg import expm

import sosmc
from sosmc._jax import jnp
from sosmc.control.sosmc import rk4_step
from sosmc.model.plant import Uncertainty, plant_derivative
from sosmc.model.terms import coriolis_force, euler_rate_transform, rotation

rng = np.random.default_rng(0)


def test_auv150_mass_matrix_matches_spec(auv150):
    M = np.asarray(auv150.M)
    expected = np.array([
        [539, 0, 0, 0, 5.88, 0], [0, 1326, 0, -5.88, 0, 0], [0, 0, 1326, 0, 0, 0],
        [0, -5.88, 0, 17.1, 0, 0], [5.88, 0, 0, 0, 1836, 0], [0, 0, 0, 0, 0, 1834],
    ])
    np.testing.assert_allclose(M, expected, atol=1e-9)
    assert auv150.free == (0, 1, 2, 4, 5)


def test_restoring_reduces_to_spec(auv150):
    for phi, theta in rng.uniform(-1, 1, (5, 2)):
        g = np.asarray(auv150.g(jnp.array([1.0, 2.0, 3.0, phi, theta, 0.4])))
        expected = [0, 0, 0, 296.1 * np.cos(theta) * np.sin(phi), 296.1 * np.sin(theta), 0]
        np.testing.assert_allclose(g, expected, atol=0.05)


@pytest.mark.parametrize("trial", range(5))
def test_coriolis_is_skew_symmetric(auv150, trial):
    nu = jnp.asarray(rng.normal(size=6))
    C = np.asarray(auv150.C(nu))
    np.testing.assert_allclose(C, -C.T, atol=1e-12)
    assert abs(float(nu @ auv150.C(nu) @ nu)) < 1e-9
    np.testing.assert_allclose(np.asarray(coriolis_force(auv150.M, nu)), C @ np.asarray(nu), atol=1e-10)


def _conservative(veh):
    return veh.replace(d_quad=jnp.zeros(6), D_L=jnp.zeros((6, 6)), W=jnp.asarray(0.0), B_f=jnp.asarray(0.0))


@pytest.mark.parametrize("which", ["free6", "auv150"])
def test_kinetic_energy_conserved_without_damping_restoring_or_input(which, request):
    veh = _conservative(request.getfixturevalue(which))
    n = veh.n_free
    Mr = veh.reduce_matrix(veh.M)
    x = jnp.concatenate([veh.reduce(jnp.array([0.8, -0.3, 0.2, 0.5, -0.2, 0.3])), jnp.zeros(n)])
    f = jnp.zeros(veh.B.shape[1])
    unc = Uncertainty.zero()
    step = jax.jit(lambda y: rk4_step(lambda t, z: plant_derivative(veh, unc, t, z, f), 0.0, y, 0.005))
    ke = lambda y: 0.5 * float(y[:n] @ Mr @ y[:n])  # noqa: E731
    e0 = ke(x)
    for _ in range(400):
        x = step(x)
    assert np.linalg.norm(np.asarray(x[:n]) - np.asarray(veh.reduce(jnp.array([0.8, -0.3, 0.2, 0.5, -0.2, 0.3])))) > 1e-2
    assert abs(ke(x) - e0) / e0 < 1e-8


def test_vehicle_at_rest_with_zero_input_stays_at_rest(auv150):
    x = jnp.concatenate([jnp.zeros(5), jnp.array([10.0, -3.0, 40.0, 0.0, 1.2])])
    xdot = plant_derivative(auv150, Uncertainty.zero(), 0.0, x, jnp.zeros(5))
    assert np.all(np.asarray(xdot) == 0.0)
    y = x
    for k in range(50):
        y = rk4_step(lambda t, z: plant_derivative(auv150, Uncertainty.zero(), t, z, jnp.zeros(5)), 0.1 * k, y, 0.1)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def _euler_from_R(R):
    return np.array([np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(R[2, 0]), np.arctan2(R[1, 0], R[0, 0])])


@pytest.mark.parametrize("trial", range(4))
def test_jacobian_matches_finite_differences_of_the_motion(trial):
    """J(eta) nu equals d eta/dt of the exact rigid motion under constant body velocity."""
    phi, theta, psi = rng.uniform(-1.2, 1.2, 3)
    nu = rng.normal(size=6)
    R0 = np.asarray(rotation(phi, theta, psi))
    h = 1e-5
    Rp, Rm = R0 @ expm(np.asarray(sosmc.model.terms.skew(jnp.asarray(nu[3:]))) * h), R0 @ expm(
        -np.asarray(sosmc.model.terms.skew(jnp.asarray(nu[3:]))) * h)
    ang_rate = (_euler_from_R(Rp) - _euler_from_R(Rm)) / (2 * h)
    eta = jnp.array([0.0, 0.0, 0.0, phi, theta, psi])
    J = np.asarray(sosmc.jacobian(eta))
    np.testing.assert_allclose(J[3:, 3:] @ nu[3:], ang_rate, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(J[:3, :3] @ nu[:3], R0 @ nu[:3], atol=1e-12)
    np.testing.assert_allclose(np.asarray(sosmc.kinematics(eta, jnp.asarray(nu))), J @ nu, atol=1e-12)
    np.testing.assert_allclose(R0.T @ R0, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.asarray(euler_rate_transform(phi, theta)), J[3:, 3:], atol=0)
