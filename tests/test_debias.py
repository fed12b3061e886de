"""Debias (issue 5): recovery of mu_s = 0.3, beta = 0.8 from our own model's start and stop
angles (two rates, three thicknesses, both protocols), gradients against finite
differences, warnings for unconstrained data, input errors."""

import numpy as np
import pytest

from granular_jax import Material
from granular_jax import fitting as F
from granular_jax.continuum import SolverOptions
from granular_jax.debias import angle_term, debias
from granular_jax.tables import validate_angles
from granular_jax.synthetic import model_angles

# the tests share the module fixture data: under xdist one worker builds it (pyproject's --dist loadgroup)
pytestmark = pytest.mark.xdist_group("debias")

OPT = SolverOptions(n_cells=32)
MAT = Material()


@pytest.fixture(scope="module")
def data():
    return model_angles()


def test_noiseless_recovery_within_one_percent(data):
    res = debias(data, options=OPT)
    assert res.fit.converged and not res.warnings
    assert abs(res.mu_s / 0.3 - 1) < 0.01 and abs(res.beta / 0.8 - 1) < 0.01
    assert abs(res.mu_s / 0.3 - 1) < 1e-6 and abs(res.beta / 0.8 - 1) < 1e-5  # in fact to solver precision
    np.testing.assert_allclose(res.rows["theta_model_deg"], data["theta_deg"], atol=1e-5)
    assert res.theta_repose_deg == pytest.approx(np.degrees(np.arctan(0.3)), abs=1e-5)
    # the bias of a start row is measured minus eq 7; stop rows minus arctan(mu_s)
    stop = res.rows["is_stop"]
    np.testing.assert_allclose(res.rows["theta_qs_deg"][stop], np.degrees(np.arctan(res.mu_s)))
    assert np.all(res.rows["bias_deg"][~stop] > 0) and np.all(res.rows["bias_deg"][stop] < 0)


def test_noisy_recovery_within_two_stderr(data):
    rng = np.random.default_rng(1)
    noisy = dict(data, theta_deg=data["theta_deg"] + 0.2 * rng.normal(size=data["theta_deg"].size),
                 theta_std_deg=np.full(data["theta_deg"].size, 0.2))
    res = debias(noisy, options=OPT)
    assert 0 < res.mu_s_stderr < 0.01 and 0 < res.beta_stderr < 0.05
    assert abs(res.mu_s - 0.3) < 2 * res.mu_s_stderr
    assert abs(res.beta - 0.8) < 2 * res.beta_stderr
    assert res.theta_repose_stderr_deg == pytest.approx(np.degrees(res.mu_s_stderr / (1 + res.mu_s**2)))


def test_gradient_matches_finite_differences():
    # tight tolerances (FD through adaptive steps is noisy); a stop solve then needs ~6000 steps
    opt = SolverOptions(n_cells=16, rtol=1e-6, atol=1e-8)
    m = validate_angles(model_angles(hs=(20.0, 60.0), rates=(10.0,), options=opt))
    m["theta_deg"] = m["theta_deg"] + np.array([0.3, -0.2, 0.1, -0.4])
    terms = [angle_term(m, MAT, opt)]
    p = dict(mu_s=0.31, beta=0.75)
    _, grad, _, jac = F.evaluate(terms, p)
    for i, k in enumerate(("mu_s", "beta")):
        eps = 1e-4 * p[k]
        lp, _, rp, _ = F.evaluate(terms, dict(p, **{k: p[k] + eps}))
        lm, _, rm, _ = F.evaluate(terms, dict(p, **{k: p[k] - eps}))
        assert grad[i] == pytest.approx((lp - lm) / (2 * eps), rel=1e-2)
        np.testing.assert_allclose(jac[:, i], (rp - rm) / (2 * eps), rtol=1e-2, atol=1e-3)


@pytest.mark.parametrize("change, message", [
    (dict(drop="theta_deg"), "missing column(s) theta_deg"),
    (dict(u_t_m_s=np.nan), "start rows need u_t_m_s"),
    (dict(h_over_d=-1.0), "thickness must be finite and > 0"),
    (dict(rate_deg_s=-1.0), "rate_deg_s must be finite and > 0"),
    (dict(theta_deg=95.0), "theta_deg must be in (-90, 90)"),
    (dict(protocol="slide"), "protocol must be start or stop"),
])
def test_bad_input(change, message):
    d = dict(h_over_d=np.array([10.0, 20.0]), d_m=np.array([7.5e-4] * 2), rate_deg_s=np.array([1.0, 1.0]),
             protocol=np.array(["start", "stop"], dtype=object), theta_deg=np.array([20.0, 15.0]),
             u_t_m_s=np.array([0.1, np.nan]))
    for k, v in change.items():
        if k == "drop":
            del d[v]
        else:
            d[k] = np.array([v] * 2, dtype=object if isinstance(v, str) else float)
    with pytest.raises(ValueError) as e:
        validate_angles(d)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_unconstrained_data_warns():
    """One thickness, one rate, start only: mu_s and beta cannot both be inferred."""
    d = model_angles(hs=(40.0,), rates=(1.0,), protocols=("start",))
    d = {k: np.concatenate([v, v]) for k, v in d.items()}
    d["theta_deg"] = d["theta_deg"] + np.array([0.1, -0.1])
    res = debias(d, options=OPT, max_iter=3)
    assert res.warnings
    assert any("cannot separate" in w or "poorly constrained" in w or "degenerate" in w for w in res.warnings)
