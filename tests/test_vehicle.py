"""Physics of the Fossen model (docs/model.md)."""

import jax
import numpy as np
import pytest
from scipy.linalg import expm

import sosmc
from sosmc._jax import jnp
from sosmc.model.plant import Uncertainty, plant_derivative
from sosmc.model.terms import coriolis_force, euler_rate_transform, rotation
from sosmc.model.integrators import rk4


def rk4_step(fun, t, y, h):
    """One classical RK4 step of y' = fun(t, y) (sosmc.model.integrators.rk4)."""
    t = jnp.asarray(t, dtype=float)
    return rk4(lambda yy, tt: fun(tt, yy), y, h, (t, t + 0.5 * h, t + h))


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
    f = lambda t, z: plant_derivative(auv150, Uncertainty.zero(), t, z, jnp.zeros(5))  # noqa: E731
    step = jax.jit(lambda t, z: rk4_step(f, t, z, 0.1))
    y = x
    for k in range(50):
        y = step(0.1 * k, y)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def _euler_from_R(R):
    return np.array([np.arctan2(R[2, 1], R[2, 2]), -np.arcsin(R[2, 0]), np.arctan2(R[1, 0], R[0, 0])])


def _zyx(phi, theta, psi):
    """R = Rz(psi) Ry(theta) Rx(phi), the product of three elementary rotations (right-handed, about x, y, z)."""
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    Ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    Rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.mark.parametrize("trial", range(4))
def test_jacobian_matches_finite_differences_of_the_motion(trial):
    """J(eta) nu equals d eta/dt of the exact rigid motion under constant body velocity.

    The attitude moves as R(t) = R0 expm(S(omega) t); the Euler angles read off R(t) by central
    differences give the angle rates, and the position moves at R0 nu_1, with R0 composed here from
    elementary rotations (not from the package's R).
    """
    phi, theta, psi = rng.uniform(-1.2, 1.2, 3)
    nu = rng.normal(size=6)
    R0 = _zyx(phi, theta, psi)
    np.testing.assert_allclose(_euler_from_R(R0), [phi, theta, psi], atol=1e-12)
    h = 1e-5
    w = nu[3:]
    Sw = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    ang_rate = (_euler_from_R(R0 @ expm(Sw * h)) - _euler_from_R(R0 @ expm(-Sw * h))) / (2 * h)
    eta = jnp.array([0.0, 0.0, 0.0, phi, theta, psi])
    J = np.asarray(sosmc.jacobian(eta))
    np.testing.assert_allclose(J[3:, 3:] @ nu[3:], ang_rate, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(J[:3, :3] @ nu[:3], R0 @ nu[:3], atol=1e-12)
    assert np.all(J[:3, 3:] == 0) and np.all(J[3:, :3] == 0)
    np.testing.assert_allclose(np.asarray(sosmc.kinematics(eta, jnp.asarray(nu))), J @ nu, atol=1e-12)


@pytest.mark.parametrize("trial", range(4))
def test_rotation_is_a_proper_rotation_and_T_inverts_the_body_rate_map(trial):
    """R(Theta) is orthonormal with det +1; T(Theta)^-1 = [[1, 0, -s(theta)], [0, c(phi), c(theta)s(phi)],
    [0, -s(phi), c(theta)c(phi)]] maps Euler-angle rates to body rates (Fossen Eq. 2.28)."""
    phi, theta, psi = rng.uniform(-1.4, 1.4, 3)
    R = np.asarray(rotation(phi, theta, psi))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    T_inv = np.array([[1.0, 0.0, -st], [0.0, cp, ct * sp], [0.0, -sp, ct * cp]])
    np.testing.assert_allclose(np.asarray(euler_rate_transform(phi, theta)) @ T_inv, np.eye(3), atol=1e-12)
    J = np.asarray(sosmc.jacobian(jnp.array([1.0, -2.0, 3.0, phi, theta, psi])))
    np.testing.assert_allclose(np.linalg.inv(J), np.block([[R.T, np.zeros((3, 3))], [np.zeros((3, 3)), T_inv]]),
                               atol=1e-10)


def test_elementary_rotations_point_the_body_axes_as_ned_expects():
    """Yaw 90 deg: body x points east (NED y). Pitch up 30 deg: body x climbs (NED z < 0).
    Roll 30 deg to starboard: body y dips (NED z > 0). Zero angles: R = I and T = I."""
    q = np.pi / 2
    np.testing.assert_allclose(np.asarray(rotation(0.0, 0.0, q)) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(rotation(0.0, 0.0, q)) @ [0, 1, 0], [-1, 0, 0], atol=1e-15)
    a = np.radians(30.0)
    np.testing.assert_allclose(np.asarray(rotation(0.0, a, 0.0)) @ [1, 0, 0], [np.cos(a), 0, -np.sin(a)], atol=1e-15)
    np.testing.assert_allclose(np.asarray(rotation(a, 0.0, 0.0)) @ [0, 1, 0], [0, np.cos(a), np.sin(a)], atol=1e-15)
    np.testing.assert_allclose(np.asarray(rotation(0.0, 0.0, 0.0)), np.eye(3), atol=0)
    np.testing.assert_allclose(np.asarray(euler_rate_transform(0.0, 0.0)), np.eye(3), atol=0)
    # a pure yaw rate at level attitude turns psi only; a pure pitch rate at 90 deg roll turns psi, not theta
    np.testing.assert_allclose(np.asarray(euler_rate_transform(0.0, 0.0)) @ [0, 0, 0.3], [0, 0, 0.3], atol=1e-15)
    np.testing.assert_allclose(np.asarray(euler_rate_transform(q, 0.0)) @ [0, 0.3, 0], [0, 0, 0.3], atol=1e-15)


def test_an_error_in_a_vehicle_file_names_the_file(tmp_path):
    """"'rigid_body.mass' must be > 0" did not say which file: the scenario's or its vehicle's."""
    from pathlib import Path

    import sosmc.io.vehicles as vehicles
    from sosmc.errors import ConfigError
    from sosmc.io.scenarios import load_scenario

    text = (Path(vehicles.__file__).parent.parent / "presets" / "auv150.toml").read_text()
    assert "mass = 490.0" in text
    (tmp_path / "light.toml").write_text(text.replace("mass = 490.0", "mass = -1.0"))
    (tmp_path / "scn.toml").write_text(load_scenario("heading").to_toml(vehicle="light.toml"))
    with pytest.raises(ConfigError, match=r"^vehicle file '.*light\.toml': 'rigid_body\.mass' must be > 0"):
        load_scenario(str(tmp_path / "scn.toml"))


@pytest.mark.parametrize("old,new,needle", [
    ("mass = 490.0", "mass = 1e300", "'rigid_body.mass' = 1e+300 is out of range: a vehicle's values must be at most "
                                     "1e+15 in size (SI units: kg, m, s, N); check its units"),
    ("r_G = [0.0, 0.0, 0.012]", "r_G = [0.0, 0.0, 1e300]", "'rigid_body.r_G[2]' = 1e+300 is out of range"),
    ("r_G = [0.0, 0.0, 0.012]", "r_G = [0.0, -2e3, 0.012]",
     "'rigid_body.r_G' = [0.0, -2000.0, 0.012] is more than 1000 m from the body origin"),
    ("r_B = [0.0, 0.0, -0.0496]", "r_B = [5e3, 0.0, -0.0496]", "'restoring.r_B' = [5000.0, 0.0, -0.0496] is more than"),
    ("weight = 4806.9", "weight = -1e300", "'restoring.weight' = -1e+300 is out of range"),
    ('name = "auv150"', 'name = " "', "'name' is empty; give the vehicle a name"),
])
def test_a_vehicle_value_beyond_any_vessel_is_named(tmp_path, old, new, needle):
    """mass = 1e300 was called a mass matrix that is not positive definite, and r_B = [1e300, 0, 0] or a weight of
    1e300 ended in 'simulation diverged' with advice on dt and gains."""
    from pathlib import Path

    import sosmc.io.vehicles as vehicles
    from sosmc.errors import ConfigError

    text = (Path(vehicles.__file__).parent.parent / "presets" / "auv150.toml").read_text()
    assert old in text
    path = tmp_path / "big.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        sosmc.load_vehicle(str(path))
    assert needle in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("scale,singular", [(1e-3, False), (1e6, False), (1.0, True)])
def test_an_input_matrix_is_singular_by_its_rank_not_its_scale(tmp_path, scale, singular):
    """|det B_r| < 1e-12 refused B = 0.001 I (det 1e-15) as singular; a B that misses a DOF is refused at any scale."""
    from pathlib import Path

    import sosmc.io.vehicles as vehicles
    from sosmc.errors import ConfigError

    text = (Path(vehicles.__file__).parent.parent / "presets" / "auv150.toml").read_text()
    columns = np.eye(6)[:, [0, 1, 2, 4, 5]] * scale
    if singular:
        columns[:, 4] = columns[:, 3]  # the yaw input pushes in pitch: nothing turns the vehicle
    rows = ", ".join("[" + ", ".join(f"{v:g}" for v in row) + "]" for row in columns)
    path = tmp_path / "b.toml"
    path.write_text(text.replace('locked = ["roll"]', f'locked = ["roll"]\nB = [{rows}]', 1))
    if singular:
        with pytest.raises(ConfigError, match="'actuation.B' restricted to the free DOFs is singular"):
            sosmc.load_vehicle(str(path))
    else:
        assert np.allclose(np.asarray(sosmc.load_vehicle(str(path)).B_r), scale * np.eye(5))
