"""Input checks on concrete and on traced values (granular_jax._checks).

A concrete bad value raises ValueError at the call; a traced one (inside jit/vmap/grad) is
checked at run time with equinox.error_if and raises with the same line. Under jax.jit the
run-time error is jax.errors.JaxRuntimeError (a RuntimeError) on a first call and, with
recent jax, ValueError on a cached call: the tests accept both and assert on the message.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granular_jax as gj
from granular_jax._checks import check_finite, check_nonnegative, check_positive, check_range
from granular_jax.continuum import SolverOptions, threshold_angle
from granular_jax.rheology import critical_thickness, steady_surface_velocity, theta_start_qs

RUNTIME = (RuntimeError, ValueError)  # JaxRuntimeError / EquinoxRuntimeError are RuntimeErrors
OPTS = SolverOptions(n_cells=16)
START = gj.Protocol.start(1.0)


def _runtime_error(fn, *args) -> str:
    with pytest.raises(RUNTIME) as info:
        jax.block_until_ready(fn(*args))
    msg = str(info.value)
    assert "traced value" in msg, msg[:500]  # the run-time check, not a trace-time one
    return msg


# ----------------------------------------------------------------------------- the checks


def test_concrete_values_come_back_unchanged_and_bad_ones_raise():
    h = np.array([0.01, 0.02])
    assert check_positive("h", h, "m") is h
    assert check_finite("x", 3.0) == 3.0
    assert check_nonnegative("u", 0.0) == 0.0
    assert check_range("phi", 0.5, 0.0, 1.0) == 0.5
    with pytest.raises(ValueError, match=r"^h must be > 0 m, got -1$"):
        check_positive("h", [1.0, -1.0], "m")
    with pytest.raises(ValueError, match=r"^phi must be in \(0, 1\), got 1$"):
        check_range("phi", 1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"^u must be >= 0 m/s, got -2$"):
        check_nonnegative("u", -2.0, "m/s")


@pytest.mark.parametrize(
    "check, bad, line",
    [
        (lambda v: check_positive("h", v, "m"), -1.0, "h must be > 0 m"),
        (lambda v: check_positive("h", v, "m"), np.nan, "h must be finite"),
        (lambda v: check_nonnegative("u_stop", v, "m/s"), -1.0, "u_stop must be >= 0 m/s"),
        (lambda v: check_range("phi", v, 0.0, 1.0), 1.5, "phi must be in (0, 1)"),
        (lambda v: check_range("p", v, 0.0, 1.0, open_=False), -0.5, "p must be in [0, 1]"),
        (lambda v: check_finite("theta_dot", v), np.inf, "theta_dot must be finite"),
    ],
)
def test_traced_bad_values_raise_at_run_time_naming_the_parameter(check, bad, line):
    fn = jax.jit(jax.vmap(lambda v: 2.0 * check(v)))
    np.testing.assert_array_equal(fn(jnp.array([0.5, 0.25])), [1.0, 0.5])  # valid: untouched
    for _ in range(2):  # first call and cached call
        assert line in _runtime_error(fn, jnp.array([0.5, bad]))


def test_eager_vmap_raises_equinox_runtime_error_and_grad_passes_through():
    with pytest.raises(eqx.EquinoxRuntimeError, match="h must be > 0 m"):
        jax.vmap(lambda v: check_positive("h", v, "m"))(jnp.array([1.0, -1.0]))
    assert jax.grad(lambda v: check_positive("x", v) ** 2)(3.0) == 6.0
    # an integer value is compared in floating point (strict dtype promotion)
    assert "i must be in (0, 10)" in _runtime_error(jax.jit(lambda i: check_range("i", i, 0.0, 10.0)), jnp.arange(3))


# ----------------------------------------------------------------------------- the API


# one compiled batched solve for the three tests below: h and mu_s both traced (vmapped), so a
# bad value of either is a run-time check naming it
BATCHED = jax.jit(jax.vmap(lambda h, m: threshold_angle(h, START, gj.Rheology(mu_s=m), gj.Material(), OPTS).theta_deg))
MU_S = gj.Rheology().mu_s


def test_threshold_angle_negative_h_under_jit_vmap_names_h():
    assert "h must be > 0 m" in _runtime_error(BATCHED, jnp.array([0.03, -0.01]), jnp.array([MU_S, MU_S]))
    assert "mu_s must be > 0" in _runtime_error(BATCHED, jnp.array([0.03, 0.03]), jnp.array([0.3, -0.1]))


def test_threshold_angle_valid_under_jit_vmap_matches_eager_and_concrete_bad_raises():
    hs = [0.02, 0.03]
    got = np.asarray(BATCHED(jnp.array(hs), jnp.array([MU_S, MU_S])))
    want = [float(threshold_angle(h, START, gj.Rheology(), gj.Material(), OPTS).theta_deg) for h in hs]
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=1e-10)
    with pytest.raises(ValueError, match=r"^h must be > 0 m, got -0.01$"):
        threshold_angle(-0.01, START, gj.Rheology(), gj.Material(), OPTS)
    with pytest.raises(ValueError, match=r"^phi must be in \(0.3, 0.91\) \(below random loose packing .*\), got 1.2$"):
        threshold_angle(0.03, START, gj.Rheology(), gj.Material(phi=1.2), OPTS)


def test_threshold_angle_gradient_wrt_mu_s_is_finite():
    f = lambda m: threshold_angle(0.03, START, gj.Rheology(mu_s=m), gj.Material(), OPTS).theta_deg
    g = jax.grad(f)(0.274)
    assert np.isfinite(float(g)) and float(g) > 0  # a higher mu_s starts later


def test_theta_start_qs_negative_h_under_jit_vmap_names_h():
    fn = jax.jit(jax.vmap(lambda h: theta_start_qs(h, 0.1)))
    assert "h must be > 0 m" in _runtime_error(fn, jnp.array([0.03, -0.01]))
    ut = jax.jit(jax.vmap(lambda u: theta_start_qs(0.03, u)))
    assert "u_t must be > 0 m/s" in _runtime_error(ut, jnp.array([0.1, 0.0]))
    hs = jnp.array([0.01, 0.03, 0.1])
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(lambda h: theta_start_qs(h, 0.1)))(hs)),
                               np.asarray(theta_start_qs(hs, 0.1)), rtol=1e-12)
    with pytest.raises(ValueError, match=r"^h must be > 0 m, got -0.01$"):
        theta_start_qs(-0.01, 0.1)
    assert np.isfinite(float(jax.grad(lambda m: theta_start_qs(0.03, 0.1, gj.Rheology(mu_s=m)))(0.274)))


def test_other_rheology_functions_check_traced_inputs():
    u = jax.jit(jax.vmap(lambda b: steady_surface_velocity(0.4, 0.03, gj.Rheology(beta=b))))
    assert "beta must be > 0" in _runtime_error(u, jnp.array([0.9, -0.9]))
    th = jax.jit(jax.vmap(lambda t: steady_surface_velocity(t, 0.03)))
    assert "theta must be in (-1.5708, 1.5708) rad" in _runtime_error(th, jnp.array([0.4, 2.0]))
    hc = jax.jit(jax.vmap(lambda d: critical_thickness(0.1, material=gj.Material(d=d))))
    assert "d must be > 0 m" in _runtime_error(hc, jnp.array([1e-3, -1e-3]))
    with pytest.raises(ValueError, match=r"^mu_s must be > 0, got -0.1$"):
        gj.theta_stop_qs(gj.Rheology(mu_s=-0.1))
