"""The continuum model against eq 6, eq 7, arctan(mu_s), the free-plug closed form, its own
refinement, and finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity, theta_start_qs
from granular_jax.continuum import SolverOptions, history, implicit_step, relax, steady_state, threshold_angle
from granular_jax.continuum.model import ChuteArgs, static_stress
from granular_jax.continuum.numpy_reference import threshold_angle_numpy
from granular_jax.sweep import sweep

D = Material().d
TIGHT = SolverOptions(rtol=1e-7, atol=1e-9, max_steps=100000)


def _args(H, theta0):
    """Dimensionless args of a layer H = h/d held at theta0 [rad] (paper rheology)."""
    return ChuteArgs(*(jnp.asarray(v) for v in (H, 0.274, 0.93, 0.52)), Protocol.constant(np.rad2deg(theta0)))


@pytest.mark.parametrize("h_over_d", [10.0, 30.0, 60.0])
def test_relaxes_to_eq6(h_over_d):
    """Held at 22 deg from rest, u(h) settles onto eq 6 (to 0.5 %; measured 0.017 %, the
    O(dz^2) error of 64 cells)."""
    _, u = relax(h_over_d * D, 22.0, 40.0)
    expected = float(steady_surface_velocity(np.deg2rad(22.0), h_over_d * D))
    assert float(u[-1]) == pytest.approx(expected, rel=5e-3)
    assert float(u[-1]) == pytest.approx(expected, rel=5e-4)


def test_discrete_steady_state_profile_matches_eq6():
    from granular_jax.rheology import steady_velocity

    args = _args(80.0, np.deg2rad(24.0))
    u, _ = steady_state(args.theta0, args, 64)
    z = np.arange(1, 65) / 64 * 80.0 * D
    exact = np.asarray(steady_velocity(z, args.theta0, 80 * D)) / float(Material().velocity_scale)
    np.testing.assert_allclose(u, exact, rtol=2e-3, atol=1e-3 * exact[-1])


def test_subcritical_layer_stays_at_rest():
    """14 deg < arctan(mu_s) = 15.3 deg, held 10 s: no creep (SPEC: sgn(0) = 0 would slide)."""
    _, u = relax(50 * D, 14.0, 10.0)
    assert float(jnp.max(jnp.abs(u))) < 1e-6
    # one huge implicit step from rest: zero to round-off of the free-fall gain dt sin(theta)
    args = _args(50.0, np.deg2rad(14.0))
    dt = 1e4
    u1, _, ok = implicit_step(jnp.zeros(64), static_stress(args.theta0, args, 64), dt, args.theta0, args)
    assert bool(ok) and float(jnp.max(jnp.abs(u1))) < 64 * np.finfo(float).eps * dt * np.sin(args.theta0)


def test_momentum_balance_of_one_step():
    """Sum of m du over the layer = dt (total weight * sin(theta) - basal stress)."""
    args = _args(40.0, np.deg2rad(21.0))
    u0, tau0 = steady_state(np.deg2rad(23.0), args, 64)
    dt = 3.0
    u1, tau1, ok = implicit_step(u0, tau0, dt, args.theta0, args)
    m = 0.52 * 40.0 / 64 * np.r_[np.ones(63), 0.5]
    lhs = float(jnp.sum(m * (u1 - u0)))
    rhs = dt * (m.sum() * np.sin(args.theta0) - float(tau1[0]))
    assert bool(ok) and lhs == pytest.approx(rhs, rel=1e-10)


def test_slow_ramps_tend_to_quasi_static_linearly():
    """theta_start -> eq 7 and theta_stop -> arctan(mu_s) linearly as the rate -> 0.

    A line through rates 0.005-0.04 deg/s extrapolates to the quasi-static angle within
    0.002 deg; the remaining gap is the 64-cell grid's O(dz^2) error in eq 6 (0.017 % in
    u), which moves eq 7 by about 2e-4 deg here.
    """
    rates = np.array([0.005, 0.01, 0.02, 0.04])
    ds = sweep([20.0], rates, options=TIGHT, progress=False)
    start = ds.theta_start.values.ravel()
    stop = ds.theta_stop.values.ravel()
    fit_start = np.polyfit(rates, start, 1)
    fit_stop = np.polyfit(rates, stop, 1)
    assert np.max(np.abs(np.polyval(fit_start, rates) - start)) < 1e-3  # linear in the rate
    assert np.max(np.abs(np.polyval(fit_stop, rates) - stop)) < 1e-3
    assert fit_start[1] == pytest.approx(float(ds.theta_start_qs.values.ravel()[0]), abs=2e-3)
    assert fit_stop[1] == pytest.approx(np.rad2deg(np.arctan(0.274)), abs=2e-3)
    assert fit_start[0] > 0 and fit_stop[0] < 0


def test_thick_start_follows_free_plug():
    """A thick layer's surface starts as a free block on a Coulomb plane:
    u_top = g / theta_dot [cos th_s + mu_s sin th_s - cos th - mu_s sin th], th_s = arctan mu_s."""
    mu, g = 0.274, 9.81
    ths = np.arctan(mu)
    ds = sweep([150.0], [1.0, 10.0], protocols=("start",), options=TIGHT, progress=False)
    for i, rate in enumerate((1.0, 10.0)):
        td = np.deg2rad(rate)
        def excess(th, td=td):
            return g / td * (np.cos(ths) + mu * np.sin(ths) - np.cos(th) - mu * np.sin(th)) - 0.1

        plug = np.rad2deg(brentq(excess, ths, ths + 0.5))
        assert float(ds.theta_start.values.ravel()[i]) == pytest.approx(plug, abs=2e-3)


def test_convergence_and_default_accuracy():
    """Grid and step refinement move the angles by < 0.02 deg; the default settings are
    within 0.05 deg of the refined reference (n = 256, rtol = 1e-6)."""
    hs, rates = [30.0, 150.0], [1.0, 10.0]
    runs = {}
    for key, opts in {
        "default": SolverOptions(),
        "n128": SolverOptions(n_cells=128, rtol=1e-6, atol=1e-8, max_steps=100000),
        "ref": SolverOptions(n_cells=256, rtol=1e-6, atol=1e-8, max_steps=100000),
    }.items():
        runs[key] = sweep(hs, rates, options=opts, progress=False)
    for var in ("theta_start", "theta_stop"):
        ref = runs["ref"][var].values
        assert np.all(np.isfinite(ref))
        assert np.max(np.abs(runs["n128"][var].values - ref)) < 0.02
        assert np.max(np.abs(runs["default"][var].values - ref)) < 0.05


def test_paper_trends():
    """Fig. 3: theta_start grows and theta_stop falls with the rate; thin layers (h < h_c)
    collapse onto the quasi-static curves; 150 d at 10 deg/s stops at a negative angle."""
    ds = sweep([10.0, 80.0, 150.0], [0.1, 1.0, 10.0], progress=False)
    start = ds.theta_start.values[:, :, 0, 0, 0]  # (h, rate)
    stop = ds.theta_stop.values[:, :, 0, 0]
    assert np.all(np.diff(start, axis=1) > 0)
    assert np.all(np.diff(stop, axis=1) < 0)
    assert np.all(start > ds.theta_start_qs.values[:, 0, 0, 0][:, None])  # inertia delays the start
    assert np.all(stop < np.rad2deg(np.arctan(0.274)))
    # h = 10 d is below h_c for 0.1 and 1 deg/s in either reading of eq 9: within 0.15 deg of eq 7
    assert np.all(np.abs(start[0, :2] - ds.theta_start_qs.values[0, 0, 0, 0]) < 0.15)
    assert np.all(np.abs(stop[0, :2] - np.rad2deg(np.arctan(0.274))) < 0.15)
    assert stop[2, 2] < 0.0


@pytest.mark.parametrize("protocol", ["start", "stop"])
def test_gradients_match_finite_differences(protocol):
    opts = SolverOptions(rtol=1e-6, atol=1e-8, max_steps=8192)
    prot = Protocol.make(protocol, 1.0)

    def angle(x):
        return threshold_angle(x[2] * D, prot, Rheology(x[0], x[1]), options=opts).theta_deg

    x0 = jnp.array([0.274, 0.93, 40.0])
    grad = jax.jit(jax.grad(angle))(x0)
    f = jax.jit(angle)
    fd = []
    for i, eps in enumerate((1e-4, 1e-4, 1e-2)):
        dx = jnp.zeros(3).at[i].set(eps)
        fd.append((f(x0 + dx) - f(x0 - dx)) / (2 * eps))
    np.testing.assert_allclose(grad, fd, rtol=1e-2)


def test_history_of_slow_start_tracks_eq6():
    """Fig. 2b: at 0.1 deg/s u_top(theta) follows the quasi-static eq 6 closely."""
    hist = history(30 * D, Protocol.make("start", 0.1), 22.0, num_saves=200)
    late = hist["theta_deg"] > 19.0
    qs = np.asarray(steady_surface_velocity(np.deg2rad(hist["theta_deg"][late]), 30 * D))
    np.testing.assert_allclose(hist["u_top_m_s"][late], qs, rtol=0.03)
    early = hist["theta_deg"] < 15.0
    assert np.max(np.abs(hist["u_top_m_s"][early])) < 1e-9


def test_unreachable_threshold_is_reported_not_invented():
    opts = SolverOptions(theta_limit_deg=16.0)
    r = threshold_angle(20 * D, Protocol.make("start", 1.0, 0.1), options=opts)
    assert not bool(r.detected) and np.isnan(float(r.theta_deg))
    assert float(theta_start_qs(20 * D, 0.1)) > np.deg2rad(16.0)


def test_default_settings_agree_with_an_independent_numpy_solver():
    """granular_jax.continuum.numpy_reference: separate NumPy code, fixed 0.002-deg steps."""
    cases = [("start", 1.0, 30.0), ("stop", 1.0, 30.0), ("stop", 10.0, 60.0)]
    solve = jax.jit(threshold_angle)
    for prot, rate, h in cases:
        ours = float(solve(h * D, Protocol.make(prot, rate)).theta_deg)
        ref = threshold_angle_numpy(h, prot, rate, 0.1 if prot == "start" else 0.0)
        assert ours == pytest.approx(ref, abs=0.05), (prot, rate, h)
