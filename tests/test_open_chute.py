"""The depth-averaged open chute (continuum/erosion.py) against closed forms and the depth-resolved model.

Fast cases share two compiled, vmapped calls (the drainage of a layer released at a fixed angle,
and the full protocol on a coarse grid). The grid/step convergence, chute-length, slow-rate,
depth-resolved and gradient cases take longer; benchmarks/bench_erosion.py runs the same cases
and prints their numbers.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax import Material, Protocol, Rheology
from granular_jax.continuum import threshold_angle
from granular_jax.continuum.erosion import (
    ChuteGeometry,
    ChuteOptions,
    chute_protocol,
    drainage,
    erosion_run,
    h_stop_kinematic,
)
from granular_jax.rheology import theta_start_qs

# the tests share its module fixtures: under xdist one worker builds them (pyproject's --dist loadgroup)
pytestmark = pytest.mark.xdist_group("open_chute")

D = Material().d
U_STOP = 0.005  # m/s
TS = np.array([5.0, 20.0])  # s: drainage snapshots

# members of the drainage batch: (h_start / d, theta [deg], mu_s, beta)
DRAIN = np.array([[5.0, 20.0, 0.274, 0.93],  # the paper's rheology
                  [5.0, 20.0, 0.2, 0.5],  # another material on the same slope
                  [20.0, 14.3, 0.274, 0.93],  # filled at the lab angle: below arctan(mu_s) = 15.3 deg
                  [5.0, 10.0, 0.274, 0.93]])
DRAIN_GEOMETRY = ChuteGeometry()  # L = 1 m, camera 0.5 m, window 0.1 m, N = 200, free outflow


@pytest.fixture(scope="module")
def drained():
    opts = ChuteOptions(t_hold_max_s=100.0)

    def one(row):
        return drainage(row[0] * D, row[1], U_STOP, TS, Rheology(row[2], row[3]), geometry=DRAIN_GEOMETRY,
                        options=opts)

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(DRAIN)))


def test_layer_below_yield_stays_exactly_at_rest(drained):
    """tan(theta) < mu_s: no cell ever moves, no mass leaves, h is the filled layer to the last bit."""
    for i in (2, 3):
        assert np.all(drained["u_s_m_s"][i] == 0.0)
        h = drained["h_over_d"][i]
        assert np.all(h == h[0, 0])  # the same bits everywhere and at both times (h_start / d up to round-off)
        assert h[0, 0] == pytest.approx(DRAIN[i, 0], rel=1e-14)
        assert drained["mass_out_over_d2"][i] == 0.0
        assert not drained["stopped"][i]  # never rose above u_stop, so never "stopped"


def test_mass_conservation_with_outflow(drained):
    """On the chute + through the outlet (its own integrated flux) = filled, to round-off."""
    err = (drained["mass_left_over_d2"] + drained["mass_out_over_d2"] - drained["mass_in_over_d2"])
    assert np.all(np.abs(err) <= 1e-12 * drained["mass_in_over_d2"])
    assert np.all(drained["mass_out_over_d2"][:2] > 0.5 * drained["mass_in_over_d2"][:2])  # it really drained


def test_kinematic_wave_drainage(drained):
    """A thin layer (h/x_c = 0.0075 << tan(theta) - mu_s = 0.09) drains as a kinematic wave from the
    closed end: u_s = 2 x / (3 t) whatever the material, and h_stop = (u_stop / A)^(2/3)
    (h_stop_kinematic) at the camera. The fan is centred slightly after t = 0 (the release is
    inertial and the hydrostatic pressure delays it): at x_c, 20 s after release, u_s is within
    5 % of 2 x_c / (3 t) (measured 4.2 %, 3.8 % at 4x the cells), the two materials within 1.5 %.
    h_stop: within 1.5 % of the leading order (measured 0.74 %) and 0.3 % of the first
    pressure correction (measured 0.16 %; at 4x the cells 0.09 %)."""
    x = DRAIN_GEOMETRY.centres_m()
    xc = DRAIN_GEOMETRY.camera_m
    t = TS[1]
    u_c = [np.interp(xc, x, drained["u_s_m_s"][i][1]) for i in (0, 1)]
    kw = 2 * xc / (3 * t)
    assert abs(u_c[0] / kw - 1) < 0.05
    assert abs(u_c[1] / u_c[0] - 1) < 0.015
    for i in (0, 1):
        rh = Rheology(DRAIN[i, 2], DRAIN[i, 3])
        lead = float(h_stop_kinematic(np.deg2rad(DRAIN[i, 1]), U_STOP, rh)) / D
        corr = float(h_stop_kinematic(np.deg2rad(DRAIN[i, 1]), U_STOP, rh, x=xc)) / D
        assert drained["stopped"][i]
        assert abs(drained["h_stop_over_d"][i] / lead - 1) < 0.015
        assert abs(drained["h_stop_over_d"][i] / corr - 1) < 0.003
    # the two materials leave different deposits (A differs), not different velocities
    assert drained["h_stop_over_d"][1] < 0.8 * drained["h_stop_over_d"][0]


# members of the protocol batch: (h_start / d, rate [deg/s], u_t [m/s])
RUNS = np.array([[20.0, 1.0, 0.1], [40.0, 1.0, 0.05], [40.0, 0.1, 0.05], [10.0, 0.1, 0.1]])
COARSE = ChuteGeometry(n_cells=100)


@pytest.fixture(scope="module")
def runs():
    def one(row):
        return erosion_run(row[0] * D, chute_protocol(row[1], row[2]), U_STOP, geometry=COARSE)

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(RUNS)))


def test_protocol_detects_holds_and_stops(runs):
    """Detection above arctan(mu_s) and above eq 7 (inertia delays it); the fast rate later than
    the slow one; mass conserved to round-off; a thin layer at 0.1 deg/s drains before its
    camera sees 0.1 m/s (the drainage wave from the closed end arrives first): not detected."""
    th = runs.theta_start_deg
    assert np.all(runs.detected[:3]) and np.all(runs.stopped[:3])
    for i in range(3):
        qs = np.rad2deg(float(theta_start_qs(RUNS[i, 0] * D, RUNS[i, 2])))
        assert th[i] > qs > np.rad2deg(np.arctan(0.274))
    assert th[1] > th[2]
    assert np.all(runs.t_stop_s[:3] > runs.t_start_s[:3])
    assert not runs.detected[3] and np.isnan(th[3]) and np.isnan(runs.h_stop_over_d[3])
    err = runs.mass_left_over_d2 + runs.mass_out_over_d2 - runs.mass_in_over_d2
    assert np.all(np.abs(err) <= 1e-12 * runs.mass_in_over_d2)


def test_hold_leaves_the_kinematic_wave_deposit(runs):
    """Held at theta_start, the deposit at the camera is the drainage closed form at that angle.
    Only the 20 d run is thin enough for it (h_stop / (x_c (tan theta - mu_s)) = 0.12): within
    2.5 % of the first pressure correction on this coarse grid (dx = 13 d, first order: measured
    1.9 %; 0.75 % at dx = 3.3 d). The 40 d runs stop only about 1 deg above arctan(mu_s), where
    h_stop / (x_c (tan theta - mu_s)) ~ 0.6 (not thin; the corrected form has no root): their
    deposit is thicker than the leading order (measured +15 % and +18 %), as the pressure
    gradient of the fan holds more back."""
    th = np.deg2rad(runs.theta_start_deg[0])
    corr = float(h_stop_kinematic(th, U_STOP, x=COARSE.camera_m)) / D
    assert abs(runs.h_stop_over_d[0] / corr - 1) < 0.025
    for i in (1, 2):
        lead = float(h_stop_kinematic(np.deg2rad(runs.theta_start_deg[i]), U_STOP)) / D
        assert runs.h_stop_over_d[i] > 1.05 * lead


# ------------------------------------------------------------------ slow cases (also benchmarks/bench_erosion.py)

CONV_RUNS = np.array([[10.0, 1.0, 0.1], [20.0, 1.0, 0.1], [40.0, 1.0, 0.1]])


def _batch(geometry, options=ChuteOptions(), runs=CONV_RUNS):
    def one(row):
        return erosion_run(row[0] * D, chute_protocol(row[1], row[2]), U_STOP, geometry=geometry, options=options)

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(runs)))


def test_grid_and_step_convergence():
    """N = 200 -> 400 cells: theta_start within 0.05 deg, h_stop within 1 %; rtol 1e-3 -> 1e-4 the same."""
    a = _batch(ChuteGeometry(n_cells=200))
    b = _batch(ChuteGeometry(n_cells=400))
    c = _batch(ChuteGeometry(n_cells=200), ChuteOptions(rtol=1e-4, atol=1e-6))
    for other in (b, c):
        assert np.all(np.abs(other.theta_start_deg - a.theta_start_deg) < 0.05)
        assert np.all(np.abs(other.h_stop_over_d / a.h_stop_over_d - 1) < 0.01)


def test_h_stop_independent_of_chute_length():
    """L = 1 -> 2 m at fixed x_c / L (same cells per metre, same window). Held at one angle, the
    deposit does not depend on the chute (drainage from rest: within 5 %). In the protocol h_stop
    follows theta_start, which moves with L where the drainage wave from the closed end reaches
    the camera before detection: the 10 d run at u_t = 0.1 detects 0.47 deg lower on the long
    chute and its deposit is 7.5 % thicker; the 20 and 40 d deposits agree within 5 % (measured
    0.2 % and 3.0 %). For the two thinner runs the ratio is the kinematic-wave one (with the
    pressure correction) at the two angles and cameras within 2 % (measured 0.1 % and 1.0 %)."""
    geos = (ChuteGeometry(length_m=1.0, camera_m=0.5, n_cells=200), ChuteGeometry(length_m=2.0, camera_m=1.0,
                                                                                 n_cells=400))
    a, b = (_batch(g) for g in geos)
    assert np.all(np.abs(b.h_stop_over_d[1:] / a.h_stop_over_d[1:] - 1) < 0.05)
    for i in (0, 1):
        kw = [float(h_stop_kinematic(np.deg2rad(r.theta_start_deg[i]), U_STOP, x=g.camera_m))
              for r, g in ((a, geos[0]), (b, geos[1]))]
        assert abs(b.h_stop_over_d[i] / a.h_stop_over_d[i] / (kw[1] / kw[0]) - 1) < 0.02
    held = []
    for g in geos:
        def one(row, g=g):
            return drainage(row[0] * D, row[1], U_STOP, TS, geometry=g, options=ChuteOptions(t_hold_max_s=200.0))

        held.append(jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray([[10.0, 19.7], [20.0, 17.0]]))))
    assert np.all(np.abs(held[1]["h_stop_over_d"] / held[0]["h_stop_over_d"] - 1) < 0.05)


LONG = ChuteGeometry(length_m=20.0, camera_m=10.0, window_m=0.5, n_cells=100)  # the camera far from both ends


def test_slow_rate_limit_is_eq7():
    """Far from both ends the layer is the infinite one: as the rate -> 0, theta_start -> eq 7
    at h_start (measured: 0.004 deg above it at 0.01 deg/s, 0.005 at 0.02, 0.24 at 1 deg/s)."""
    r = _batch(LONG, runs=np.array([[20.0, 0.01, 0.05], [20.0, 0.02, 0.05], [20.0, 1.0, 0.05]]))
    qs = np.rad2deg(float(theta_start_qs(20 * D, 0.05)))
    excess = r.theta_start_deg - qs
    assert 0 < excess[0] < 0.01 and excess[0] <= excess[1] < 0.02
    assert excess[2] > 10 * excess[1]


def test_upstream_agrees_with_the_depth_resolved_model():
    """Far from the ends, theta_start of the open chute against the depth-resolved model
    (``threshold_angle``, same ramp from 14.3 deg, same u_t). They differ because the depth
    average imposes the steady Bagnold profile (u_s = 5 u / 3, base friction from the depth
    averaged I) during the acceleration, where the resolved profile lags at depth: the depth
    average starts earlier. Tolerance: 0.15 deg at 1 deg/s (measured 0.03-0.11 deg for 10-40 d),
    0.03 deg at 0.1 deg/s (measured 0.003-0.022 deg), and always below the resolved model."""
    rows = np.array([[10.0, 1.0, 0.05], [20.0, 1.0, 0.05], [40.0, 1.0, 0.05], [40.0, 0.1, 0.05]])
    r = _batch(LONG, runs=rows)
    for row, th in zip(rows, r.theta_start_deg):
        ref = float(threshold_angle(row[0] * D, Protocol.start(row[1], row[2], theta0_deg=14.3)).theta_deg)
        tol = 0.15 if row[1] == 1.0 else 0.03
        assert -tol < th - ref < 0


def test_gradients_match_finite_differences():
    """d theta_start / d mu_s (through the detection event) and d t_stop / d mu_s (through both
    events and the hold) in reverse mode against central differences (eps = 3e-4; the
    differences agree to 0.01 % between eps = 1e-3 and 3e-4), on a short coarse chute: measured
    0.2 % and 0.8 %. (d h_stop / d mu_s is not asserted here: h_stop(t_stop) is the difference of
    the state's sensitivity at fixed t and dh/dt times dt_stop / d mu_s, which nearly cancel
    (168 - 163 d per unit mu_s at detection), so any error of the event times' derivatives is
    amplified. With error-controlled steps, which diffrax's controller holds fixed in reverse mode,
    it is 3.5 % off; with steps at the CFL cap, as ``erosion-fit`` runs, 0.05 %:
    tests/test_erosion_fit.py asserts it there.)"""
    geo = ChuteGeometry(length_m=0.5, camera_m=0.25, window_m=0.05, n_cells=50)

    def f(mu_s):
        r = erosion_run(20 * D, chute_protocol(1.0, 0.1), U_STOP, Rheology(mu_s=mu_s), geometry=geo)
        return r.theta_start_deg, r.t_stop_s

    g_th = jax.jit(jax.grad(lambda m: f(m)[0]))(0.274)
    g_t = jax.jit(jax.grad(lambda m: f(m)[1]))(0.274)
    ff = jax.jit(f)
    eps = 3e-4
    (tp, sp), (tm, sm) = ff(0.274 + eps), ff(0.274 - eps)
    assert float(g_th) == pytest.approx(float(tp - tm) / (2 * eps), rel=0.01)
    assert float(g_t) == pytest.approx(float(sp - sm) / (2 * eps), rel=0.02)


def test_float32_is_refused_with_a_message():
    """In float32 the open chute's runs end 'not detected' (measured), silently: the API refuses
    it, naming the setting, before any work."""
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            erosion_run(0.0075, chute_protocol(1.0, 0.1), 0.005)
    finally:
        jax.config.update("jax_enable_x64", True)
