"""The Fossen terms against Fossen's own code: R(Theta), T(Theta), M_RB, C(nu) and g(eta).

The fixture tests/data/fossen_gnc_reference.json: outputs of Fossen's PythonVehicleSimulator lib/gnc.py
at 60 random vehicles (Rzyx, Tzyx, m2c, gvect, and H' M_CG H for the rigid-body mass about the origin),
computed independently of this package. Its vehicles have W != B and r_G, r_B
off the origin in all three axes, so every term of g(eta) (Fossen Eq. 4.6) is exercised; the
AUV-150 preset (W = B, x_G = x_B = 0) cannot tell a sign error in the (W - B) or x_G terms.

Both model forms are checked: the matrix form (:mod:`sosmc.model.terms`, the Vehicle pytree) and
the component form the compiled loop runs (:mod:`sosmc.model._components`).
"""

import json
from pathlib import Path

import numpy as np
import pytest

import sosmc  # noqa: F401  (float64)
from sosmc._jax import jnp
from sosmc.model import _components as C
from sosmc.model import terms
from sosmc.model.plant import Uncertainty, nominal_derivative, plant_derivative
from sosmc.model.vehicle import Vehicle

FIXTURE = Path(__file__).parent / "data" / "fossen_gnc_reference.json"
CASES = json.loads(FIXTURE.read_text())["cases"]
IDS = [f"vehicle{i}" for i in range(len(CASES))]


def _a(v):
    return np.asarray(v, dtype=float)


def _close(got, want, rel=1e-11):
    """Equal to round-off: atol relative to the largest entry of the reference."""
    want = _a(want)
    np.testing.assert_allclose(_a(got), want, rtol=rel, atol=rel * max(1.0, np.abs(want).max()))


def _eta(c):
    return jnp.array([0.0, 0.0, 0.0, c["phi"], c["theta"], c["psi"]])


def _eta_list(c):
    """eta as the loop passes it: traced components (here jnp scalars), position static zeros."""
    return [0.0, 0.0, 0.0, jnp.asarray(c["phi"]), jnp.asarray(c["theta"]), jnp.asarray(c["psi"])]


def _stack(rows):
    return np.array([[float(v) for v in row] for row in rows])


def _vehicle(c):
    """A 6-DOF vehicle with the case's rigid body and restoring terms, M_A chosen so M = M_RB + M_A is the case's M."""
    M_RB = _a(c["M_RB"])
    return Vehicle(
        mass=jnp.asarray(c["m"]), r_G=jnp.asarray(c["r_G"]), inertia=jnp.asarray(c["I_o"]),
        M_A=jnp.asarray(_a(c["M"]) - M_RB), D_L=jnp.zeros((6, 6)), d_quad=jnp.zeros(6),
        W=jnp.asarray(c["W"]), B_f=jnp.asarray(c["B"]), r_B=jnp.asarray(c["r_B"]), g0=jnp.asarray(9.81),
        B=jnp.eye(6), name="fossen-case",
    )


def test_fixture_vehicles_are_not_neutral_or_centred():
    """Guard the fixture's power: W != B and every coordinate of r_G and r_B non-zero in every case."""
    assert len(CASES) == 60
    for c in CASES:
        assert abs(c["W"] - c["B"]) > 0.5  # N; g(eta)'s force rows are (W - B) times sines and cosines
        assert np.all(np.abs(c["r_G"]) > 1e-4) and np.all(np.abs(c["r_B"]) > 1e-4)
        assert abs(c["theta"]) < 1.3  # away from T(Theta)'s singularity at 90 deg
    assert min(abs(c["phi"]) for c in CASES) > 1e-3 and max(abs(c["theta"]) for c in CASES) > 1.0


# --------------------------------------------------------------------------- rotation and Euler-rate transform
@pytest.mark.parametrize("c", CASES, ids=IDS)
def test_rotation_and_rate_transform_equal_fossen_rzyx_tzyx(c):
    """R(Theta) (Fossen Eq. 2.18) and T(Theta) (Eq. 2.29) equal gnc.Rzyx and gnc.Tzyx, in both forms and inside J."""
    _close(terms.rotation(c["phi"], c["theta"], c["psi"]), c["Rzyx"])
    _close(terms.euler_rate_transform(c["phi"], c["theta"]), c["Tzyx"])
    _close(_stack(C.rotation(C.attitude(_eta_list(c)))), c["Rzyx"])
    _close(_stack(C.rate_transform(C.attitude(_eta_list(c)))), c["Tzyx"])
    J = np.asarray(terms.jacobian(_eta(c)))
    _close(J[:3, :3], c["Rzyx"])
    _close(J[3:, 3:], c["Tzyx"])
    assert np.all(J[:3, 3:] == 0) and np.all(J[3:, :3] == 0)
    # eta' = J(eta) nu, the product the loop computes without forming J
    want = np.concatenate([_a(c["Rzyx"]) @ _a(c["nu"][:3]), _a(c["Tzyx"]) @ _a(c["nu"][3:])])
    _close(terms.kinematics(_eta(c), jnp.asarray(c["nu"])), want)
    _close([float(v) for v in C.kinematics(C.attitude(_eta_list(c)), [jnp.asarray(v) for v in c["nu"]])], want)


# --------------------------------------------------------------------------- rigid-body mass
@pytest.mark.parametrize("c", CASES, ids=IDS)
def test_rigid_body_mass_about_origin_equals_fossen(c):
    """M_RB(m, r_G, I_o) (Fossen Eq. 3.44) equals Fossen's H(r_G)' M_CG H(r_G), in both forms and on the Vehicle."""
    _close(terms.rigid_body_mass(c["m"], jnp.asarray(c["r_G"]), jnp.asarray(c["I_o"])), c["M_RB"])
    M = C.rigid_body_mass(jnp.asarray(c["m"]), [jnp.asarray(v) for v in c["r_G"]],
                          [[jnp.asarray(v) for v in row] for row in c["I_o"]])
    _close(_stack(M), c["M_RB"])
    _close(_vehicle(c).M_RB, c["M_RB"])


# --------------------------------------------------------------------------- Coriolis
@pytest.mark.parametrize("c", CASES, ids=IDS)
def test_coriolis_matrix_and_force_equal_fossen_m2c(c):
    """C(nu) of a symmetric M (Fossen Eq. 3.46/6.43) equals gnc.m2c(M, nu); C(nu) nu equals m2c(M, nu) nu in both forms."""
    M, nu = jnp.asarray(c["M"]), jnp.asarray(c["nu"])
    Cn = _a(c["m2c"])
    _close(terms.coriolis_matrix(M, nu), Cn)
    _close(_vehicle(c).C(nu), Cn)
    want = Cn @ _a(c["nu"])
    _close(terms.coriolis_force(M, nu), want)
    got = C.coriolis_force([[jnp.asarray(v) for v in row] for row in c["M"]], [jnp.asarray(v) for v in c["nu"]])
    _close([float(v) for v in got], want)


# --------------------------------------------------------------------------- restoring
@pytest.mark.parametrize("c", CASES, ids=IDS)
def test_restoring_forces_equal_fossen_gvect(c):
    """g(eta) of weight W at r_G and buoyancy B at r_B (Fossen Eq. 4.6) equals gnc.gvect, in both forms and on the Vehicle."""
    W, B, r_G, r_B = c["W"], c["B"], c["r_G"], c["r_B"]
    _close(terms.restoring(W, B, jnp.asarray(r_G), jnp.asarray(r_B), _eta(c)), c["gvect"])
    _close(_vehicle(c).g(_eta(c)), c["gvect"])
    got = C.restoring(jnp.asarray(W), jnp.asarray(B), [jnp.asarray(v) for v in r_G], [jnp.asarray(v) for v in r_B],
                      C.attitude(_eta_list(c)))
    _close([float(v) for v in got], c["gvect"])
    # and with plain Python numbers (the component form's static branch)
    got = C.restoring(float(W), float(B), [float(v) for v in r_G], [float(v) for v in r_B],
                      C.attitude([0.0, 0.0, 0.0, float(c["phi"]), float(c["theta"]), float(c["psi"])]))
    _close([float(v) for v in got], c["gvect"])


def test_restoring_force_rows_are_net_weight_rotated_into_the_body_frame():
    """Independent of the fixture: g's force rows are -R(Theta)' [0, 0, W - B] (net weight acts down in NED)."""
    for c in CASES[:10]:
        R = _a(c["Rzyx"])
        want = -R.T @ np.array([0.0, 0.0, c["W"] - c["B"]])
        _close(np.asarray(terms.restoring(c["W"], c["B"], jnp.asarray(c["r_G"]), jnp.asarray(c["r_B"]), _eta(c)))[:3],
               want)
        # moment rows: -(r_G x R' W e_z - r_B x R' B e_z), the moments of gravity and buoyancy about the origin
        ez = R.T @ np.array([0.0, 0.0, 1.0])
        m = -(np.cross(c["r_G"], c["W"] * ez) - np.cross(c["r_B"], c["B"] * ez))
        _close(np.asarray(terms.restoring(c["W"], c["B"], jnp.asarray(c["r_G"]), jnp.asarray(c["r_B"]), _eta(c)))[3:],
               m)


# --------------------------------------------------------------------------- the state equation the loop runs
@pytest.mark.parametrize("c", CASES[:12], ids=IDS[:12])
def test_state_derivative_solves_fossen_equation_of_motion(c):
    """nu' of the compiled-loop path satisfies M nu' = f - m2c(M, nu) nu - gvect (no damping), eta' = J nu."""
    veh = _vehicle(c)
    x = jnp.concatenate([jnp.asarray(c["nu"]), _eta(c)])
    f = jnp.asarray(np.random.default_rng(len(IDS)).normal(scale=300.0, size=6))
    want_force = np.asarray(f) - _a(c["m2c"]) @ _a(c["nu"]) - _a(c["gvect"])
    want_eta = np.concatenate([_a(c["Rzyx"]) @ _a(c["nu"][:3]), _a(c["Tzyx"]) @ _a(c["nu"][3:])])
    for xdot in (nominal_derivative(veh, x, f), plant_derivative(veh, Uncertainty.zero(), 0.3, x, f)):
        xdot = np.asarray(xdot)
        _close(_a(c["M"]) @ xdot[:6], want_force, rel=1e-10)
        _close(xdot[6:], want_eta)
