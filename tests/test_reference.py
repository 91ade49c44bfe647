"""Reference trajectories (docs/scenarios.md): exact derivatives and the yaw series."""

import jax
import numpy as np
import pytest

import sosmc
from sosmc._jax import jnp
from sosmc.model.reference import depth_reference, eta_d, heading_reference, lawnmower_reference, reference_point

REFS = {
    "depth": depth_reference(),
    "heading": heading_reference(),
    "lawnmower_series": lawnmower_reference(25, 15),
    "lawnmower_tangent": lawnmower_reference(20, 10, yaw="tangent"),
}


@pytest.mark.parametrize("name", REFS)
@pytest.mark.parametrize("t", [0.3, 17.0, 61.0, 140.5])
def test_reference_derivatives_match_finite_differences(auv150, name, t):
    ref = REFS[name]
    h = 1e-4
    rp = reference_point(auv150, ref, t)
    fd = (np.asarray(eta_d(ref, t + h)) - np.asarray(eta_d(ref, t - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(rp.eta_dot), fd[list(auv150.free)], rtol=1e-6, atol=1e-8)
    nu_p, nu_m = reference_point(auv150, ref, t + h).nu, reference_point(auv150, ref, t - h).nu
    np.testing.assert_allclose(np.asarray(rp.nu_dot), (np.asarray(nu_p) - np.asarray(nu_m)) / (2 * h),
                               rtol=1e-5, atol=1e-7)
    # nu_d maps back onto eta_d' through the reduced J
    J = np.asarray(auv150.reduce_matrix(sosmc.jacobian(eta_d(ref, t))))
    np.testing.assert_allclose(J @ np.asarray(rp.nu), np.asarray(rp.eta_dot), atol=1e-12)


def test_lawnmower_yaw_series_is_a_trapezoid_following_the_tangent():
    t = jnp.linspace(0, 200, 2001)
    yaw = lambda ref: np.asarray(jax.jit(jax.vmap(lambda s: eta_d(ref, s)[5]))(t))  # noqa: E731
    series, tangent = yaw(REFS["lawnmower_series"]), yaw(lawnmower_reference(25, 15, yaw="tangent"))
    assert series.max() == pytest.approx(np.pi / 2, abs=0.03)
    assert series.min() == pytest.approx(-np.pi / 2, abs=0.03)
    assert np.degrees(np.abs(series - tangent)).max() < 8.0
    assert eta_d(REFS["lawnmower_series"], 0.0)[5] == 0.0


def test_lawnmower_size_and_start():
    e0 = np.asarray(eta_d(lawnmower_reference(30, 20), 0.0))
    np.testing.assert_allclose(e0[:3], [0.0, 15.0, 50.0], atol=1e-12)
    scn = sosmc.load_scenario("lawnmower_30x20")
    np.testing.assert_allclose(np.asarray(scn.initial_state())[5:8], [0.0, 15.0, 50.0], atol=1e-12)


def test_depth_and_heading_reference_end_points():
    np.testing.assert_allclose(np.asarray(eta_d(REFS["depth"], 300.0)), [75, 0, 27, 0, np.radians(20), 0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(eta_d(REFS["heading"], 30.0)), [7.5, 4.32, 0, 0, 0, np.radians(30)],
                               atol=1e-12)
    assert jnp.asarray(eta_d(REFS["heading"], 0.0))[5] == pytest.approx(np.radians(30))
