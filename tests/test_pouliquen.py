"""The Pouliquen-Forterre law (rheology.PouliquenForterre) and the open chute that uses it, against
closed forms: the flow rule Fr = beta h / h_stop(theta) - gamma, the deposit h_stop(theta) of a
drained layer (and its grid convergence), the start of a layer at rest at arctan mu_s(h), rest
below both, the reaction time and the repeated protocol, gradients against finite differences,
vmap over the law's parameters, and the checks of bad parameters.

The chute cases share three compiled, vmapped calls (module fixtures); the grid convergence
compiles one program per grid (50, 100, 200 cells)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax import Material
from granular_jax.continuum.erosion import (
    ChuteGeometry,
    ChuteOptions,
    chute_protocol,
    drainage,
    erosion_repeat,
    erosion_run,
)
from granular_jax.continuum.saint_venant import PFCell
from granular_jax.rheology import PouliquenForterre

pytestmark = pytest.mark.xdist_group("pouliquen")

D = Material().d
G = Material().g
PF = PouliquenForterre()  # glass beads (Pouliquen & Forterre 2002)


def cell(law: PouliquenForterre) -> PFCell:
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return PFCell(f(law.tan1), f(law.tan2), f(law.tan3), f(law.beta), f(law.L_m / D), f(law.gamma), f(law.kappa))


# ------------------------------------------------------------------ the law itself


def test_law_closed_forms():
    """mu_d(h, Fr) = tan theta exactly at Fr = beta h / h_stop(theta) - gamma; the branches join
    at Fr = beta; for gamma = 0 mu_s(h) > mu(h, Fr) on the intermediate branch (weakening); mu_s
    and mu_d tend to tan z3 and tan z1 for thick layers."""
    h = np.array([2.0, 5.0, 20.0, 60.0]) * D
    for law in (PF, PouliquenForterre(gamma=0.5)):
        for theta_deg in (21.5, 23.0, 27.0, 30.0):
            th = np.deg2rad(theta_deg)
            fr = law.froude_steady(h, th)
            ok = fr > 0
            assert np.allclose(np.asarray(law.mu_dynamic(h, fr))[ok], np.tan(th), rtol=1e-13, atol=0)
        b = law.beta
        assert np.allclose(law.mu(h, b * (1 - 1e-12)), law.mu(h, b), rtol=1e-10)
        assert np.allclose(law.mu(h, 1e-300), law.mu_static(h), rtol=0.8)  # (1e-300 / beta)^kappa = 0.5
    assert np.all(PF.mu(h, 0.5 * PF.beta) < PF.mu_static(h))  # gamma = 0: the intermediate branch weakens
    assert float(PF.mu_static(1.0)) == pytest.approx(np.tan(np.deg2rad(22.2)), abs=1e-3)
    assert float(PF.mu_dynamic(1.0, 1.0)) == pytest.approx(np.tan(np.deg2rad(21.0)), abs=1e-3)
    # h_stop(theta): L (tan z2 - tan theta) / (tan theta - tan z1), inf / 0 outside (z1, z2)
    th = np.deg2rad(23.0)
    want = 0.65e-3 * (np.tan(np.deg2rad(30.7)) - np.tan(th)) / (np.tan(th) - np.tan(np.deg2rad(21.0)))
    assert float(PF.h_stop(th)) == pytest.approx(want, rel=1e-14)
    assert float(PF.h_stop(np.deg2rad(20.0))) == np.inf and float(PF.h_stop(np.deg2rad(31.0))) == 0.0
    assert float(PF.theta_start(20 * D)) == pytest.approx(np.arctan(float(PF.mu_static(20 * D))), rel=1e-15)


def test_law_gradients_and_vmap():
    """d h_stop / d (zeta1, zeta2, L) and d theta_start / d (zeta3, L) against central differences;
    the law vmaps over its own parameters."""
    th = np.deg2rad(23.0)

    def hs(z1, z2, L):
        return PouliquenForterre(z1, z2, 22.2, 0.136, L).h_stop(th)

    x = (21.0, 30.7, 0.65e-3)
    g = jax.grad(hs, argnums=(0, 1, 2))(*x)
    for k, eps in enumerate((1e-5, 1e-5, 1e-9)):
        xp, xm = list(x), list(x)
        xp[k] += eps
        xm[k] -= eps
        assert float(g[k]) == pytest.approx(float(hs(*xp) - hs(*xm)) / (2 * eps), rel=1e-6)

    def ts(z3, L):
        return PouliquenForterre(21.0, 30.7, z3, 0.136, L).theta_start(20 * D)

    g = jax.grad(ts, argnums=(0, 1))(22.2, 0.65e-3)
    assert float(g[0]) == pytest.approx(float(ts(22.2 + 1e-5, 0.65e-3) - ts(22.2 - 1e-5, 0.65e-3)) / 2e-5, rel=1e-6)
    assert float(g[1]) == pytest.approx(float(ts(22.2, 0.65e-3 + 1e-9) - ts(22.2, 0.65e-3 - 1e-9)) / 2e-9, rel=1e-6)
    Ls = jnp.array([0.3e-3, 0.65e-3, 1.0e-3])
    out = jax.vmap(lambda L: PouliquenForterre(L_m=L).h_stop(th))(Ls)
    assert np.allclose(out, [float(PouliquenForterre(L_m=float(L)).h_stop(th)) for L in Ls], rtol=1e-15)


@pytest.mark.parametrize("kwargs, words", [
    (dict(zeta1_deg=-1.0), ("zeta1_deg", "> 0")),
    (dict(zeta1_deg=85.0, zeta2_deg=86.0), ("zeta1_deg", "<= 80")),
    (dict(zeta2_deg=20.0), ("zeta2_deg", "> zeta1_deg")),
    (dict(zeta3_deg=20.0), ("zeta3_deg", "[zeta1_deg, zeta2_deg]")),
    (dict(zeta3_deg=31.0), ("zeta3_deg", "[zeta1_deg, zeta2_deg]")),
    (dict(beta=0.0), ("beta", "> 0")),
    (dict(L_m=0.0), ("L_m", "> 0")),
    (dict(L_m=2.0), ("L_m", "<= 1")),
    (dict(gamma=-0.1), ("gamma", ">= 0")),
    (dict(kappa=0.0), ("kappa", "> 0")),
    (dict(kappa=2.0), ("kappa", "<= 1")),
    (dict(beta=float("nan")), ("beta", "finite")),
])
def test_bad_parameters_name_the_parameter_and_its_range(kwargs, words):
    with pytest.raises(ValueError) as e:
        PouliquenForterre(**kwargs).validate()
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_traced_bad_parameters_fail_at_run_time():
    f = eqx.filter_jit(lambda z3: PouliquenForterre(zeta3_deg=z3).validate().zeta3_deg)
    assert float(f(jnp.asarray(22.0))) == 22.0
    with pytest.raises(Exception, match="zeta3_deg must be in"):
        f(jnp.asarray(35.0))
    g = eqx.filter_jit(lambda L: PouliquenForterre(L_m=L).validate().L_m)
    with pytest.raises(Exception, match="L_m must be > 0"):
        g(jnp.asarray(-1.0))


# ------------------------------------------------------------------ the exact implicit step


def _uniform(law, h_over_d, theta_deg, dt, n, u0=0.0):
    """A uniform layer (no fluxes): n exact friction steps of length dt [sqrt(d/g)] from u0."""
    c = cell(law)
    th = jnp.deg2rad(theta_deg)
    h = jnp.full((1,), h_over_d)

    def body(u, _):
        u1 = c.step(h, u + dt * jnp.sin(th), dt, th)
        return u1, u1[0]

    return jax.lax.scan(body, jnp.full((1,), u0), None, length=n)[1]


@pytest.mark.parametrize("gamma", [0.0, 0.5])
def test_steady_uniform_flow_rule(gamma):
    """The uniform layer's backward-Euler steady state is exactly mu_d(h, Fr) = tan theta, so it
    must reach Fr = beta h / h_stop(theta) - gamma (h = 20 d at 23, 25, 28 deg; Fr 0.7-7.9)."""
    law = PouliquenForterre(gamma=gamma)
    for theta_deg in (23.0, 25.0, 28.0):
        u = _uniform(law, 20.0, theta_deg, 50.0, 4000)  # backward Euler: the steady state for any dt
        fr = float(u[-1]) / np.sqrt(20.0 * np.cos(np.deg2rad(theta_deg)))
        want = float(law.froude_steady(20 * D, np.deg2rad(theta_deg)))
        assert want > law.beta
        assert fr == pytest.approx(want, rel=1e-10)


def test_start_rest_and_arrest_of_a_uniform_layer():
    """Exactly at rest for tan theta <= mu_s(h) (0.01 deg below arctan mu_s(20 d) = 22.627 deg), in
    motion just above it; a layer thinner than h_stop(theta) set moving at Fr = 1 comes exactly to
    rest, one thicker than h_stop keeps flowing (hysteresis: arctan mu_s(h) > theta)."""
    th_s = np.rad2deg(float(PF.theta_start(20 * D)))
    assert np.all(_uniform(PF, 20.0, th_s - 0.01, 1.0, 200) == 0.0)
    assert np.all(_uniform(PF, 20.0, th_s + 0.01, 1.0, 200) > 0.0)
    theta = 22.0
    h_stop = float(PF.h_stop(np.deg2rad(theta))) / D  # 8.2 d; both layers below arctan mu_s(h)
    for h, stops in ((0.9 * h_stop, True), (1.1 * h_stop, False)):
        assert theta < np.rad2deg(float(PF.theta_start(h * D)))
        u = _uniform(PF, h, theta, 1.0, 3000, u0=np.sqrt(h * np.cos(np.deg2rad(theta))))
        assert (u[-1] == 0.0) == stops


def test_the_step_solves_the_implicit_equation():
    """Random cells, steps and velocities: either rest with |v| <= dt cos mu_s(h), or |u| solves
    u + dt cos theta mu(h, |u| / c) sgn u = v to round-off (both branches), in 8 Newton steps;
    also with gamma = 0.5 and 2, where the intermediate branch strengthens for thin layers (there
    a root below Fr = 1e-300 beta is rest in double precision)."""
    rng = np.random.default_rng(0)
    h = rng.uniform(0.5, 50.0, 4000)
    th = np.deg2rad(23.0)
    for dt, law in ((1e-3, PF), (0.1, PF), (1.0, PF), (5.0, PF), (1.0, PouliquenForterre(gamma=0.5)),
                    (5.0, PouliquenForterre(gamma=2.0))):
        c = cell(law)
        v = rng.uniform(-1, 1, h.size) * (3 * np.sqrt(h) + dt) * rng.uniform(0, 1, h.size) ** 3
        u = np.asarray(c.step(jnp.asarray(h), jnp.asarray(v), dt, th))
        a, cc = dt * np.cos(th), np.sqrt(h * np.cos(th))
        mv = u != 0
        # at rest: rest solves the step, or (strengthening branch) the moving root has Fr < 1e-300 beta
        bound = np.maximum(law.mu_static(h[~mv] * D), law.mu(h[~mv] * D, 1e-300 * law.beta))
        assert np.all(np.abs(v[~mv]) <= a * np.asarray(bound) * (1 + 1e-15))
        mu = np.asarray(law.mu(h[mv] * D, np.abs(u[mv]) / cc[mv]))
        assert np.max(np.abs(u[mv] + a * mu * np.sign(u[mv]) - v[mv])) < 1e-13 * np.max(np.abs(v))
        assert np.any(np.abs(u[mv]) / cc[mv] < law.beta) and np.any(np.abs(u[mv]) / cc[mv] > law.beta)


def test_step_gradients_match_finite_differences():
    """d u_1 / d (zeta1, zeta3, L, kappa) of one step on the intermediate branch (Newton, the last step
    differentiated: the implicit function theorem) and on the dynamic branch (closed form)."""
    th = jnp.deg2rad(23.0)

    def u1(p, v):
        law = PouliquenForterre(p[0], 30.7, p[1], 0.136, p[2], 0.0, p[3])
        return cell(law).step(jnp.full((1,), 20.0), jnp.full((1,), v), 1.0, th)[0]

    p = jnp.array([21.0, 22.2, 0.65e-3, 1e-3])
    c0 = np.sqrt(20 * np.cos(th))
    for v, branch in ((0.388 + 0.05 * c0, "intermediate"), (0.388 + 0.5 * c0, "dynamic")):
        fr = float(u1(p, v)) / c0
        assert (fr < 0.136) == (branch == "intermediate")
        g = jax.grad(u1)(p, v)
        for k, eps in enumerate((1e-6, 1e-6, 1e-10, 1e-7)):
            e = jnp.zeros(4).at[k].set(eps)
            fd = (u1(p + e, v) - u1(p - e, v)) / (2 * eps)
            assert float(g[k]) == pytest.approx(float(fd), rel=1e-5, abs=1e-12)


# ------------------------------------------------------------------ the open chute

THETA = 22.9  # deg: h_stop = 3.85 d, arctan mu_s(20 d) = 22.63 deg
TS = np.array([2.0, 5.0, 30.0])  # s
DRAIN_GEOMETRY = ChuteGeometry(n_cells=100)  # 1 m, camera at 0.5 m, window 0.1 m
# members: h_start / d, theta [deg], zeta1 [deg], L [m]
DRAIN = np.array([[20.0, THETA, 21.0, 0.65e-3],
                  [20.0, THETA, 21.0, 0.50e-3],  # another L: the vmap over the law
                  [20.0, THETA, 20.0, 0.65e-3],  # another zeta1
                  [20.0, 22.0, 21.0, 0.65e-3],  # below arctan mu_s(20 d), above h_stop(22) = 8.2 d: rest
                  [3.0, THETA, 21.0, 0.65e-3]])  # below h_stop: rest


def _law(row):
    return PouliquenForterre(zeta1_deg=row[2], L_m=row[3])


@pytest.fixture(scope="module")
def drained():
    def one(row):
        return drainage(row[0] * D, row[1], 0.0, TS, _law(row), geometry=DRAIN_GEOMETRY,
                        options=ChuteOptions(t_hold_max_s=60.0))

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(DRAIN)))


def test_drained_layer_leaves_h_stop(drained):
    """Released at rest at 22.9 deg (above arctan mu_s), the layer flows out and comes exactly to
    rest (u = 0 in every cell, the camera's velocity reached 0: u_stop = 0); the deposit at the
    camera is h_stop(theta) of each member's law within 4 % (measured +3.2 %, +2.4 %, +2.0 %; cf.
    the grid-converged value below), and along the whole chute within 5 % once all of it is at
    rest (30 s); mass on the chute + outflow = filled, to round-off."""
    for i in range(3):
        hs = float(_law(DRAIN[i]).h_stop(np.deg2rad(DRAIN[i, 1]))) / D
        assert drained["stopped"][i]
        assert np.all(drained["u_s_m_s"][i][-1] == 0.0)
        assert abs(drained["h_stop_over_d"][i] / hs - 1) < 0.04
        assert np.all(np.abs(drained["h_over_d"][i][-1] / hs - 1) < 0.05)  # the whole chute at rest at 30 s
    assert drained["h_stop_over_d"][1] < drained["h_stop_over_d"][0]  # smaller L: thinner deposit
    assert drained["h_stop_over_d"][2] < drained["h_stop_over_d"][0]  # smaller zeta1: smaller h_stop
    err = drained["mass_left_over_d2"] + drained["mass_out_over_d2"] - drained["mass_in_over_d2"]
    assert np.all(np.abs(err) <= 1e-12 * drained["mass_in_over_d2"])


def test_layers_below_both_thresholds_stay_exactly_at_rest(drained):
    """tan theta <= mu_s(h): not a cell moves, the layer keeps its bits, nothing leaves."""
    for i in (3, 4):
        assert np.all(drained["u_s_m_s"][i] == 0.0)
        assert np.all(drained["h_over_d"][i] == drained["h_over_d"][i][0, 0])
        assert drained["h_over_d"][i][0, 0] == pytest.approx(DRAIN[i, 0], rel=1e-14)
        assert drained["mass_out_over_d2"][i] == 0.0


def test_deposit_grid_convergence():
    """The deposit under a camera at 0.2 m (window 0.15-0.25 m) on N = 50, 100, 200 cells: the
    differences shrink faster than first order (observed order p = log2(d1 / d2), measured 2.8:
    3.9457, 3.9524, 3.9534 d), and the Richardson value h(200) + (h(200) - h(100)) / (2^p - 1) is
    within 4 % of h_stop(theta) = 3.852 d (measured +2.6 %: the deposit of the drained flow is a
    little thicker than h_stop, a property of the equations, not of the grid)."""
    hs = []
    for n in (50, 100, 200):
        def one(h, n=n):
            return drainage(h * D, THETA, 0.0, TS[:1], PF, geometry=ChuteGeometry(n_cells=n, camera_m=0.2),
                            options=ChuteOptions(t_hold_max_s=60.0))["h_stop_over_d"]

        hs.append(float(jax.jit(one)(20.0)))
    d1, d2 = hs[0] - hs[1], hs[1] - hs[2]
    assert abs(d2) < 0.5 * abs(d1)
    p = np.log2(abs(d1 / d2))
    rich = hs[2] + (hs[2] - hs[1]) / (2**p - 1)
    h_stop = float(PF.h_stop(np.deg2rad(THETA))) / D
    print(f"deposit N=50,100,200: {hs}, order {p:.2f}, Richardson {rich:.4f}, h_stop {h_stop:.4f}")
    assert p > 0.9
    assert abs(rich / h_stop - 1) < 0.04


# members of the protocol batch: (rate [deg/s], u_t [m/s], reaction [s])
RUNS = np.array([[0.1, 0.01, 0.0], [1.0, 0.01, 0.0], [1.0, 0.1, 0.0], [1.0, 0.1, 0.25]])
RUN_GEOMETRY = ChuteGeometry(n_cells=50)


@pytest.fixture(scope="module")
def runs():
    def one(row):
        return erosion_run(20 * D, chute_protocol(row[0], row[1]), 0.0, PF, geometry=RUN_GEOMETRY,
                           options=ChuteOptions(t_hold_max_s=60.0), reaction_s=row[2])

    return jax.device_get(jax.jit(jax.vmap(one))(jnp.asarray(RUNS)))


def test_ramped_start_at_mu_s(runs):
    """A layer filled at 14.3 deg and tilted at theta_dot starts exactly when tan theta = mu_s(h)
    and is seen at u_t after the acceleration: arctan mu_s(h) + theta_dot tau_min <= theta_threshold
    <= arctan mu_s(h) + sqrt(6 u_t cos theta theta_dot / (5 g)), the bounds of the acceleration
    g (sin theta - cos theta mu) with mu between mu_d(h, beta) (the weakest friction) and mu_s(h)
    (the friction stays below it up to u_s = 0.36 m/s): tau_min = 3 u_t / (5 g cos theta (tan
    theta_threshold - mu_d(h, beta))). The solve starts at the onset angle itself
    (``saint_venant.rest_onset_theta``), so no step's slack enters the lower bound.
    Measured excess 0.027 and 0.249 deg at 1 deg/s (u_t = 0.01, 0.1 m/s), 0.0027 deg at 0.1 deg/s."""
    th_s = float(PF.theta_start(20 * D))
    mu_min = float(PF.mu_dynamic(20 * D, PF.beta))
    for row, th in zip(RUNS[:3], runs.theta_threshold_deg[:3]):
        rate = np.deg2rad(row[0])
        thr = np.deg2rad(th)
        tau_min = 3 * row[1] / (5 * G * np.cos(thr) * (np.tan(thr) - mu_min))
        hi = np.sqrt(6 * row[1] * np.cos(th_s) * rate / (5 * G))
        assert th_s + rate * tau_min <= thr <= th_s + hi


def test_protocol_holds_and_leaves_h_stop(runs):
    """Every run is detected, held and comes exactly to rest (u_stop = 0); the deposit at the camera
    is h_stop(theta_start) of the held angle within 6 % (a short coarse chute: dx = 27 d); mass
    conserved to round-off; with no reaction time the measured u_t is the threshold."""
    assert np.all(runs.detected) and np.all(runs.stopped)
    for i in range(len(RUNS)):
        hs = float(PF.h_stop(np.deg2rad(runs.theta_start_deg[i]))) / D
        assert abs(runs.h_stop_over_d[i] / hs - 1) < 0.06
    assert np.allclose(runs.u_t_measured_m_s[:3], RUNS[:3, 1], rtol=1e-6)
    err = runs.mass_left_over_d2 + runs.mass_out_over_d2 - runs.mass_in_over_d2
    assert np.all(np.abs(err) <= 1e-12 * runs.mass_in_over_d2)


def test_reaction_time(runs):
    """0.25 s of reaction: the ramp is held 0.25 s after the crossing, theta_start = theta_threshold
    + 0.25 s x 1 deg/s exactly; the same crossing as without it; the camera then sees more than u_t."""
    assert runs.theta_threshold_deg[3] == pytest.approx(runs.theta_threshold_deg[2], abs=1e-9)
    assert runs.theta_start_deg[3] == pytest.approx(runs.theta_threshold_deg[3] + 0.25, abs=1e-9)
    assert runs.t_hold_s[3] == pytest.approx(runs.t_start_s[3] + 0.25, abs=1e-9)
    assert runs.u_t_measured_m_s[3] > 1.5 * RUNS[3, 1]


def test_repeated_runs_from_the_previous_deposit():
    """Three runs: each starts from the previous run's deposit at the previous held angle; the
    deposit restarts where tan theta reaches mu_s of the deposit (within 0.3 deg: the deposit is not
    uniform), so theta_start rises and h_stop falls from run to run."""
    res = jax.device_get(jax.jit(lambda h: erosion_repeat(h * D, chute_protocol(1.0, 0.05), 0.0, 3, PF,
                                                          geometry=RUN_GEOMETRY,
                                                          options=ChuteOptions(t_hold_max_s=60.0)))(20.0))
    assert np.all(res.detected) and np.all(res.stopped)
    assert res.h_initial_over_d[0] == pytest.approx(20.0, rel=1e-12)
    assert np.allclose(res.h_initial_over_d[1:], res.h_stop_over_d[:-1], rtol=1e-12)
    assert np.all(np.diff(res.theta_start_deg) > 0) and np.all(np.diff(res.h_stop_over_d) < 0)
    for k in (1, 2):
        th_s = np.rad2deg(float(PF.theta_start(res.h_initial_over_d[k] * D)))
        assert abs(res.theta_threshold_deg[k] - th_s) < 0.3


def test_chute_gradients_match_finite_differences():
    """Reverse mode through the open chute (diffrax, the exact friction steps): d u_s(camera, 1 s
    after release at 24 deg) / d (zeta1, zeta2, L) against central differences (eps = 1e-4 deg,
    1e-4 deg, 1e-8 m; the differences agree to 1e-9 with eps / 4): measured 1.4e-5, 1.8e-6,
    2.2e-6 relative."""
    geo = ChuteGeometry(n_cells=50)
    w = jnp.asarray(geo.camera_weights())

    def f(p):
        law = PouliquenForterre(zeta1_deg=p[0], zeta2_deg=p[1], L_m=p[2])
        r = drainage(20 * D, 24.0, 0.0, np.array([1.0]), law, geometry=geo, options=ChuteOptions(t_hold_max_s=1.0))
        return r["u_s_m_s"][0] @ w

    p = jnp.array([21.0, 30.7, 0.65e-3])
    g = jax.jit(jax.grad(f))(p)
    ff = jax.jit(f)
    for k, eps in enumerate((1e-4, 1e-4, 1e-8)):
        e = jnp.zeros(3).at[k].set(eps)
        fd = (ff(p + e) - ff(p - e)) / (2 * eps)
        assert float(g[k]) == pytest.approx(float(fd), rel=1e-4)
