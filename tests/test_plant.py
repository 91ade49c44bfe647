"""The plant's uncertainty sets (docs/uncertainty.md) are what docs/uncertainty.md writes."""

import numpy as np
import pytest

from sosmc._jax import jnp
from sosmc.errors import ConfigError
from sosmc.model.plant import Uncertainty, excitation, nominal_derivative, plant_derivative
from sosmc.io.uncertainty import named_uncertainty, parse_linear_form

rng = np.random.default_rng(2)


def spec_delta_C(nu):
    u, v, w, p, q, r = nu
    return np.array([
        [0, 0, 0, 0, 10 * w, -16 * v + 5.88 * p],
        [0, 0, 0, -13 * w, 0, 53 * u - 5.88 * q],
        [0, 0, 0, 5.88 * p, 150 * u, 0],
        [0, 130 * w, -150 * v, 0, 400 * r, -150 * q + 10 * u],
        [150 * w, 0, 120 * u - 6 * q, 300 * r, 0, 5.88 * v],
        [-150 * v + 1.88 * p, -50 * u + 4.88 * q, 0, 183 * q, -5.88 * v, 0],
    ])


def test_reference_set_matches_spec():
    unc = named_uncertainty("reference")
    nu = rng.normal(size=6)
    np.testing.assert_allclose(np.einsum("ijk,k->ij", np.asarray(unc.d_coriolis), nu), spec_delta_C(nu), atol=1e-12)
    np.testing.assert_allclose(np.asarray(unc.payload), [15, 15, 15, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(unc.d_quad), [10, 12, 13, 0, 10, 5])
    assert float(unc.d_restoring) == 314.2
    assert float(excitation(unc, -2.0)) == pytest.approx(abs(np.sin(2.0)))


def test_none_plant_is_the_nominal_model(auv150):
    x, f = jnp.asarray(rng.normal(0, 0.3, 10)), jnp.asarray(rng.normal(0, 30, 5))
    np.testing.assert_allclose(np.asarray(plant_derivative(auv150, Uncertainty.zero(), 1.3, x, f)),
                               np.asarray(nominal_derivative(auv150, x, f)), rtol=1e-12, atol=1e-12)


def test_payload_slows_the_surge_response(auv150):
    """At t = pi/2 the reference payload adds 15 kg to M11: the same surge force accelerates less."""
    x, f = jnp.zeros(10), jnp.array([100.0, 0, 0, 0, 0])
    a_nom = float(plant_derivative(auv150, Uncertainty.zero(), np.pi / 2, x, f)[0])
    a_pay = float(plant_derivative(auv150, Uncertainty.zero().replace(payload=named_uncertainty("reference").payload),
                                   np.pi / 2, x, f)[0])
    M = np.array(auv150.reduce_matrix(auv150.M))
    assert a_nom == pytest.approx(np.linalg.solve(M, [100.0, 0, 0, 0, 0])[0], rel=1e-12)
    M[0, 0] += 15.0  # e(pi/2) = 1; the surge-pitch coupling M15 = 5.88 stays
    assert a_pay == pytest.approx(np.linalg.solve(M, [100.0, 0, 0, 0, 0])[0], rel=1e-12)
    assert a_pay < a_nom


def test_table2_mass_changes_weight_not_buoyancy(auv150):
    """20 kg extra mass at e = 1 makes the vehicle heavy: it sinks (+z in NED) from rest."""
    unc = named_uncertainty("table2").replace(d_r_G=jnp.zeros(3), d_inertia=jnp.zeros(3), d_added_mass=jnp.zeros(6))
    xdot = plant_derivative(auv150, unc, np.pi / 2, jnp.zeros(10), jnp.zeros(5))
    assert float(xdot[2]) == pytest.approx(20 * 9.81 / (1326 + 20), rel=1e-9)


def test_random_set_is_reproducible_and_bounded():
    a, b, c = (named_uncertainty("random", seed=s) for s in (7, 7, 8))
    ref, t2 = named_uncertainty("reference"), named_uncertainty("table2")
    np.testing.assert_array_equal(np.asarray(a.d_coriolis), np.asarray(b.d_coriolis))
    assert not np.allclose(np.asarray(a.d_quad), np.asarray(c.d_quad))
    assert np.all((np.asarray(a.d_quad) >= 0) & (np.asarray(a.d_quad) <= 2 * np.asarray(ref.d_quad)))
    assert np.all(np.abs(np.asarray(a.d_r_G)) <= np.asarray(t2.d_r_G))


@pytest.mark.parametrize("text,coef", [("10w", [0, 0, 10, 0, 0, 0]), ("-16v+5.88p", [0, -16, 0, 5.88, 0, 0]),
                                       ("-u", [-1, 0, 0, 0, 0, 0]), ("0", [0] * 6)])
def test_linear_forms(text, coef):
    np.testing.assert_allclose(parse_linear_form(text, "x"), coef)


@pytest.mark.parametrize("text", ["10x", "3", "u*v", "1e"])
def test_bad_linear_forms_are_named(text):
    with pytest.raises(ConfigError, match="x"):
        parse_linear_form(text, "x")
