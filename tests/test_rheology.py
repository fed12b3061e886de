"""Quasi-static theory (paper eqs 6-9) against closed forms and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax import Material, Rheology
from granular_jax.rheology import (
    critical_thickness,
    critical_thickness_deg_reading,
    inertia_rate_threshold,
    inertial_number,
    steady_surface_velocity,
    steady_velocity,
    theta_start_qs,
    theta_stop_qs,
)

D = 0.75e-3


def test_theta_stop_is_arctan_mu_s():
    assert np.rad2deg(float(theta_stop_qs())) == pytest.approx(15.3, abs=0.05)  # the paper's 15.3 deg


def test_steady_profile_has_local_mu_of_I():
    """Eq 6 is the profile whose local I satisfies mu(I) = tan(theta) at every depth."""
    theta, h = np.deg2rad(22.0), 40 * D
    m = Material()
    z = jnp.linspace(0.1 * h, 0.9 * h, 7)
    shear = jax.vmap(jax.grad(lambda zz: steady_velocity(zz, theta, h)))(z)
    sigma_zz = m.rho * m.phi * m.g * np.cos(theta) * (h - z)
    mu = Rheology().mu(inertial_number(shear, sigma_zz, m))
    np.testing.assert_allclose(mu, np.tan(theta), rtol=1e-12)


def test_eq7_inverts_eq6():
    hs = np.array([10.0, 40.0, 150.0]) * D
    for u_t in (0.01, 0.1, 0.3):
        th = theta_start_qs(hs, u_t)
        np.testing.assert_allclose(steady_surface_velocity(th, hs), u_t, rtol=1e-9)
        # eq 7 written as h(theta_start, u_t)
        r, m = Rheology(), Material()
        h7 = (3 * r.beta * m.d * u_t / (2 * (np.tan(th) - r.mu_s) * np.sqrt(m.phi * m.g * np.cos(th)))) ** (2 / 3)
        np.testing.assert_allclose(h7, hs, rtol=1e-9)


def test_eq7_gradient_matches_finite_differences():
    f = lambda mu_s, beta, h: theta_start_qs(h, 0.1, Rheology(mu_s, beta))  # noqa: E731
    g = jax.grad(f, argnums=(0, 1, 2))(0.274, 0.93, 30 * D)
    eps = 1e-6
    fd = [(f(0.274 + eps, 0.93, 30 * D) - f(0.274 - eps, 0.93, 30 * D)) / (2 * eps),
          (f(0.274, 0.93 + eps, 30 * D) - f(0.274, 0.93 - eps, 30 * D)) / (2 * eps),
          (f(0.274, 0.93, 30 * D * (1 + eps)) - f(0.274, 0.93, 30 * D * (1 - eps))) / (2 * eps * 30 * D)]
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_critical_thickness_both_readings():
    """Eq 9: 89, 415, 1926 d with theta_dot in rad/s; 6, 28, 130 d read in deg/s (SPEC)."""
    rates = np.array([10.0, 1.0, 0.1])
    np.testing.assert_allclose(critical_thickness(np.deg2rad(rates)) / D, [89.4, 414.9, 1925.8], rtol=2e-3)
    np.testing.assert_allclose(critical_thickness_deg_reading(rates) / D, [6.01, 27.9, 129.6], rtol=2e-3)


def test_eq8_reduces_to_eq9_up_to_its_angular_factor():
    """At h = h_c the eq 8 threshold equals theta_dot times the angular factor (0.88-0.95)."""
    theta_dot = np.deg2rad(1.0)
    hc = critical_thickness(theta_dot)
    for th_deg in (15.3, 20.0, 27.0):
        th = np.deg2rad(th_deg)
        factor = np.sqrt(np.cos(th)) / (1 / np.cos(th) - 0.5 * (np.tan(th) - 0.274) * np.sin(th))
        assert 0.87 < factor < 0.96
        assert float(inertia_rate_threshold(hc, th)) == pytest.approx(theta_dot * factor, rel=1e-10)
