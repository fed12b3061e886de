"""Calibration (issue 4): recovery of mu_s = 0.274, beta = 0.93 from our own model, gradients
against central finite differences, the fitting core's error handling."""

import numpy as np
import pytest

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity
from granular_jax import calibrate as C
from granular_jax import fitting as F
from granular_jax.continuum import SolverOptions, surface_velocity
from granular_jax.synthetic import NGF_TRUE, nonlocal_steady_flows, nonlocal_steady_u, nonlocal_transient_series

TRUE = dict(mu_s=0.274, beta=0.93)
D = 0.75e-3


def _steady_data():
    ang = np.repeat(np.arange(20.0, 27.0), 3)
    h = np.tile([20.0, 30.0, 40.0], 7) * D
    u = np.asarray(steady_surface_velocity(np.deg2rad(ang), h, Rheology(), Material()))
    return ang, h, u


def _local_data():
    I = np.linspace(0.02, 0.5, 25)
    return I, TRUE["mu_s"] + TRUE["beta"] * I


def test_local_noiseless_recovery():
    I, mu = _local_data()
    r = C.calibrate(local=dict(I=I, mu=mu), x0=dict(mu_s=0.5, beta=0.3))
    assert r.converged and r.iterations > 1
    assert abs(r.mu_s / 0.274 - 1) < 5e-3 and abs(r.beta / 0.93 - 1) < 5e-3
    assert abs(r.mu_s / 0.274 - 1) < 1e-8  # in fact exact


def test_steady_noiseless_recovery():
    ang, h, u = _steady_data()
    r = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=u, d_m=D, phi=0.52), x0=dict(mu_s=0.35, beta=0.5))
    assert r.converged
    assert abs(r.mu_s / 0.274 - 1) < 1e-8 and abs(r.beta / 0.93 - 1) < 1e-8


def test_steady_with_adam_optimiser():
    import optax

    ang, h, u = _steady_data()
    r = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=u, d_m=D, phi=0.52), x0=dict(mu_s=0.35, beta=0.5),
                    optimizer=optax.adam(0.02))
    assert abs(r.mu_s / 0.274 - 1) < 5e-3 and abs(r.beta / 0.93 - 1) < 5e-3


def test_noisy_recovery_within_two_stderr():
    """5 % noise, 20 realisations each: about 95 % should lie within 2 standard errors
    (binomial: >= 16 of 20 fails with probability < 2 % if the errors are right)."""
    ang, h, u = _steady_data()
    I, mu = _local_data()
    inside = dict(steady=0, local=0)
    for seed in range(20):
        rng = np.random.default_rng(seed)
        un = u * (1 + 0.05 * rng.normal(size=u.size))
        rs = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=un, d_m=D, phi=0.52, sigma=0.05 * u))
        mun = mu * (1 + 0.05 * rng.normal(size=mu.size))
        rl = C.calibrate(local=dict(I=I, mu=mun, sigma=0.05 * mu))
        for k, r in (("steady", rs), ("local", rl)):
            inside[k] += all(abs(r.values[p] - TRUE[p]) < 2 * r.stderr[p] for p in TRUE)
            assert 0 < r.mu_s_stderr < 0.05 and 0 < r.beta_stderr < 0.2
    assert inside["steady"] >= 16 and inside["local"] >= 16, inside


def test_steady_and_local_gradients_match_finite_differences():
    ang, h, u = _steady_data()
    I, mu = _local_data()
    rng = np.random.default_rng(3)
    terms = [C.steady_term(ang, h, u * (1 + 0.05 * rng.normal(size=u.size)), D, 0.52),
             C.local_term(I, mu + 0.01 * rng.normal(size=I.size))]
    p = dict(mu_s=0.29, beta=0.85)
    loss, grad, _, _ = F.evaluate(terms, p)
    for i, k in enumerate(("mu_s", "beta")):
        eps = 1e-6 * p[k]
        lp = F.evaluate(terms, dict(p, **{k: p[k] + eps}))[0]
        lm = F.evaluate(terms, dict(p, **{k: p[k] - eps}))[0]
        assert grad[i] == pytest.approx((lp - lm) / (2 * eps), rel=1e-6)


def test_phi_with_local_and_steady():
    """phi enters eq 6 only as sqrt(phi) / beta: the local points fix beta, the steady ones phi."""
    ang, h, u = _steady_data()
    I, mu = _local_data()
    u2 = np.asarray(steady_surface_velocity(np.deg2rad(ang), h, Rheology(), Material(phi=0.6)))
    r = C.calibrate(local=dict(I=I, mu=mu), steady=dict(angle_deg=ang, h_m=h, u_top_m_s=u2, d_m=D, phi=0.52),
                    fit=("mu_s", "beta", "phi"))
    assert r.phi == pytest.approx(0.6, rel=1e-6) and r.beta == pytest.approx(0.93, rel=1e-6)
    r2 = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=u2, d_m=D, phi=0.52), fit=("mu_s", "beta", "phi"))
    assert any("cannot separate" in w or "degenerate" in w or "poorly" in w for w in r2.warnings)


def test_fewer_points_than_parameters():
    with pytest.raises(ValueError, match="fewer than the 2 parameters"):
        C.calibrate(local=dict(I=[0.1], mu=[0.4]))


OPT32 = SolverOptions(n_cells=32)


def _transient_series(noise=0.0, seed=0):
    """u_top(t) of a start and a stop ramp at 10 deg/s from our own PDE solution."""
    rng = np.random.default_rng(seed)
    out = []
    for prot, h in (("start", 20.0), ("stop", 30.0)):
        ts = np.linspace(0.0, 1.2, 65)[1:]
        u = np.asarray(surface_velocity(ts, h * D, Protocol.make(prot, 10.0), Rheology(), Material(), OPT32))
        sig = 0.05 * np.max(np.abs(u))
        out.append(dict(t_s=ts, u_top_m_s=u + noise * np.max(np.abs(u)) * rng.normal(size=u.size), h_m=h * D,
                        protocol=prot, rate_deg_s=10.0, sigma_m_s=sig))
    return out


def test_transient_noiseless_and_noisy_recovery():
    r = C.calibrate(transient=_transient_series(), x0=dict(mu_s=0.3, beta=0.8), options=OPT32)
    assert r.converged
    assert abs(r.mu_s / 0.274 - 1) < 5e-3 and abs(r.beta / 0.93 - 1) < 5e-3
    assert abs(r.mu_s / 0.274 - 1) < 1e-7 and abs(r.beta / 0.93 - 1) < 1e-6
    rn = C.calibrate(transient=_transient_series(0.05, seed=2), x0=dict(mu_s=0.3, beta=0.8), options=OPT32)
    assert 0 < rn.mu_s_stderr < 0.02 and 0 < rn.beta_stderr < 0.1
    for k in TRUE:
        assert abs(rn.values[k] - TRUE[k]) < 2 * rn.stderr[k], (k, rn.values[k], rn.stderr[k])


def test_transient_gradient_matches_finite_differences():
    opt = SolverOptions(n_cells=16, rtol=1e-7, atol=1e-9)
    series = _transient_series(0.05, seed=4)
    terms = [C.transient_term(series, Material(), opt, max_points=16)]
    p = dict(mu_s=0.28, beta=0.9)
    _, grad, _, _ = F.evaluate(terms, p)
    for i, k in enumerate(("mu_s", "beta")):
        eps = 1e-4 * p[k]
        lp = F.evaluate(terms, dict(p, **{k: p[k] + eps}))[0]
        lm = F.evaluate(terms, dict(p, **{k: p[k] - eps}))[0]
        assert grad[i] == pytest.approx((lp - lm) / (2 * eps), rel=1e-3)


# ----------------------------------------------------------------------------- the nonlocal (NGF) model (issue 13)


def test_nonlocal_steady_model_against_closed_forms():
    """Independent checks of the steady NGF loss's model: A = 0 is eq 6 (to the 32-cell grid's
    discretisation of the surface velocity), below h_stop(theta) the layer is at rest (g_min = 0),
    and A > 0 slows thin layers (h = 8 d at 21 deg: about 0.64 of eq 6)."""
    from granular_jax.rheology import h_stop

    ang, h = np.array([21.0, 24.0, 26.0]), np.array([8.0, 20.0, 40.0]) * D
    u6 = np.asarray(steady_surface_velocity(np.deg2rad(ang), h, Rheology(), Material()))
    np.testing.assert_allclose(nonlocal_steady_u(dict(NGF_TRUE, A=0.0), ang, h), u6, rtol=2e-3)
    hs = float(h_stop(21.0)) / D  # 2.27 d
    u = nonlocal_steady_u(NGF_TRUE, np.full(3, 21.0), np.array([0.9 * hs, 1.2 * hs, 8.0]) * D)
    assert u[0] == 0.0 and u[1] > 1e-3
    assert 0.6 < u[2] / u6[0] < 0.7


def test_nonlocal_steady_recovers_A_and_bic_says_whether_it_is_needed():
    """Fit mu_s, beta, A to the NGF model's own steady flows: noiseless to 1e-6 from A = 0.3; with
    2 % noise within 2.5 standard errors, BIC far lower than the local fit's, and the fit's Jacobian
    dr/dp against central finite differences of the model. eq 6 data (A = 0) with the same noise: BIC
    does not prefer NGF, and the fitted A stays below what 2 % noise can resolve (A = 0.15 slows the 8 d
    layers by about (0.15 / 0.48)^2 x 36 % = 3.5 %; the linearised stderr of A is not used there: the
    residuals depend on A^2 near A = 0)."""
    from granular_jax.rheology import Nonlocal

    opt, ngf = SolverOptions(n_cells=32), Nonlocal(g_min=0.0)
    data = nonlocal_steady_flows()
    r = C.calibrate(steady=data, model="nonlocal", x0=dict(A=0.3), options=opt, nonlocal_rheology=ngf)
    assert r.converged and r.names == ("mu_s", "beta", "A") and r.model == "nonlocal"
    for k, v in NGF_TRUE.items():
        assert abs(r.values[k] / v - 1) < 1e-6, (k, r.values[k])
    assert r.rheology.A == pytest.approx(0.48, rel=1e-6) and r.rheology.t0 == 1e-3
    rng = np.random.default_rng(1)
    noisy = dict(data, u_top_m_s=data["u_top_m_s"] * (1 + 0.02 * rng.normal(size=data["h_m"].size)))
    rn, rl = (C.calibrate(steady=noisy, model=m, options=opt, nonlocal_rheology=ngf) for m in ("nonlocal", "local"))
    for k, v in NGF_TRUE.items():
        assert abs(rn.values[k] - v) < 2.5 * rn.stderr[k], (k, rn.values[k], rn.stderr[k])
    assert 0 < rn.stderr["A"] < 0.05
    assert rl.bic - rn.bic > 20, (rl.bic, rn.bic)
    m = rn.n_points
    assert rn.bic == pytest.approx(m * np.log(rn.chi2 / m) + 3 * np.log(m), rel=1e-12)
    assert rn.aic == pytest.approx(m * np.log(rn.chi2 / m) + 6, rel=1e-12)
    sigma = np.abs(noisy["u_top_m_s"])  # the steady loss's default sigma (relative residuals)
    for i, k in enumerate(("mu_s", "beta", "A")):
        eps = 1e-6 * rn.values[k]
        up, um = (nonlocal_steady_u(dict(rn.values, **{k: rn.values[k] + s}), data["angle_deg"], data["h_m"])
                  for s in (eps, -eps))
        np.testing.assert_allclose(rn.jacobian[:, i], (up - um) / (2 * eps) / sigma, rtol=1e-5, atol=1e-6)
    u6 = np.asarray(steady_surface_velocity(np.deg2rad(data["angle_deg"]), data["h_m"], Rheology(), Material()))
    loc = dict(data, u_top_m_s=u6 * (1 + 0.02 * rng.normal(size=u6.size)))
    rn, rl = (C.calibrate(steady=loc, model=m, options=opt, nonlocal_rheology=ngf) for m in ("nonlocal", "local"))
    assert rn.values["A"] < 0.15, rn.values
    assert rn.bic > rl.bic - 2.0, (rn.bic, rl.bic)
    assert rn.chi2 < rl.chi2 * (1 + 1e-3), (rn.chi2, rl.chi2)  # NGF contains mu(I): A -> 0
    # thin layers faster than eq 6 (as this DEM's are): A runs off to 0, and mu_s, beta must still reach
    # mu(I)'s optimum (a global-norm clip of the LM log-step, taken up by A's, stopped them at 3.7 x its chi2)
    fast = dict(data, u_top_m_s=u6 * (1 + 0.4 * D / data["h_m"]))
    rn, rl = (C.calibrate(steady=fast, model=m, options=opt, nonlocal_rheology=ngf) for m in ("nonlocal", "local"))
    assert rn.converged and rn.values["A"] < 1e-3, rn.values
    assert rn.chi2 < rl.chi2 * (1 + 1e-3), (rn.chi2, rl.chi2, rn.values, rl.values)


def test_nonlocal_bad_input():
    from granular_jax.rheology import Nonlocal

    data = _steady_data()
    st = dict(angle_deg=data[0], h_m=data[1], u_top_m_s=data[2], d_m=D, phi=0.52)
    with pytest.raises(ValueError, match="model must be one of local, nonlocal"):
        C.calibrate(steady=st, model="ngf")
    with pytest.raises(ValueError, match="A .*needs model='nonlocal'"):
        C.calibrate(steady=st, fit=("mu_s", "beta", "A"))
    with pytest.raises(ValueError, match="A is not constrained by the local loss"):
        C.calibrate(local=dict(I=[0.1, 0.2, 0.3], mu=[0.3, 0.4, 0.5]), model="nonlocal")
    with pytest.raises(ValueError, match="A must be >= 0"):
        C.calibrate(steady=st, model="nonlocal", nonlocal_rheology=Nonlocal(A=-0.1))
    with pytest.raises(ValueError, match="initial A must be finite and > 0"):
        C.calibrate(steady=st, model="nonlocal", x0=dict(A=0.0))


def test_nonlocal_transient_recovers_A():
    """The transient NGF loss (benchmarks/bench_calibrate.py --nonlocal runs the same): noiseless
    series recovered to 1e-6 from (0.3, 0.8, 0.3) (measured 3e-10, 2e-9, 1e-8); 5 % noise within 2.5
    standard errors, BIC prefers NGF over mu(I) fitted to the same series."""
    opt = SolverOptions(n_cells=16)
    r = C.calibrate(transient=nonlocal_transient_series(options=opt), model="nonlocal",
                    x0=dict(mu_s=0.3, beta=0.8, A=0.3), options=opt)
    assert r.converged
    for k, v in NGF_TRUE.items():
        assert abs(r.values[k] / v - 1) < 1e-6, (k, r.values[k])
    noisy = nonlocal_transient_series(0.05, seed=2, options=opt)
    rn = C.calibrate(transient=noisy, model="nonlocal", x0=dict(mu_s=0.3, beta=0.8, A=0.3), options=opt)
    rl = C.calibrate(transient=noisy, model="local", x0=dict(mu_s=0.3, beta=0.8), options=opt)
    for k, v in NGF_TRUE.items():
        assert abs(rn.values[k] - v) < 2.5 * rn.stderr[k], (k, rn.values[k], rn.stderr[k])
    assert rl.bic - rn.bic > 10, (rl.bic, rn.bic)


def test_nonlocal_transient_gradient_matches_finite_differences():
    from granular_jax.rheology import Nonlocal

    opt = SolverOptions(n_cells=16, rtol=1e-7, atol=1e-9, max_steps=65536)
    series = nonlocal_transient_series(0.05, seed=4, options=SolverOptions(n_cells=16))
    terms = [C.transient_term(series, Material(), opt, max_points=16, ngf=Nonlocal())]
    p = dict(mu_s=0.28, beta=0.9, A=0.45)
    names = ("mu_s", "beta", "A")
    _, grad, _, _ = F.evaluate(terms, p, fit=names)
    for i, k in enumerate(names):
        eps = 1e-4 * p[k]
        lp = F.evaluate(terms, dict(p, **{k: p[k] + eps}), fit=names)[0]
        lm = F.evaluate(terms, dict(p, **{k: p[k] - eps}), fit=names)[0]
        assert grad[i] == pytest.approx((lp - lm) / (2 * eps), rel=1e-3), k
