"""Calibration (issue 4): recovery of mu_s = 0.274, beta = 0.93 from our own model, gradients
against central finite differences, the fitting core's error handling."""

import numpy as np
import pytest

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity
from granular_jax import calibrate as C
from granular_jax.continuum import SolverOptions, surface_velocity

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
    loss, grad, _, _ = C.evaluate(terms, p)
    for i, k in enumerate(("mu_s", "beta")):
        eps = 1e-6 * p[k]
        lp = C.evaluate(terms, dict(p, **{k: p[k] + eps}))[0]
        lm = C.evaluate(terms, dict(p, **{k: p[k] - eps}))[0]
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
    _, grad, _, _ = C.evaluate(terms, p)
    for i, k in enumerate(("mu_s", "beta")):
        eps = 1e-4 * p[k]
        lp = C.evaluate(terms, dict(p, **{k: p[k] + eps}))[0]
        lm = C.evaluate(terms, dict(p, **{k: p[k] - eps}))[0]
        assert grad[i] == pytest.approx((lp - lm) / (2 * eps), rel=1e-3)
