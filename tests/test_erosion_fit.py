"""erosion-fit (issue 31, item 3): lab runs in, material out.

Runs made by the model itself on a short coarse chute (0.2 m, camera at 0.1 m, 10 cells: the
tests' grid, chosen for speed) with Gaussian noise are fitted back; the fit's reverse-mode Jacobian
is compared with central differences of the same residuals; runs no mu(I) law makes give a
warning; bad files and flags give exit 2 with one line and write nothing. Every fit of a law here
has the same shapes (8 runs), so the fitting core's jitted step compiles once per law.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from granular_jax import Rheology
from granular_jax.cli import main
from granular_jax.continuum.erosion import ChuteGeometry, ChuteOptions
from granular_jax.continuum.erosion_fit import (
    data_rows,
    fit_runs,
    law_spec,
    model_run,
    model_runs,
    synthetic_runs,
)
from granular_jax.params import Material
from granular_jax.rheology import PouliquenForterre
from granular_jax.tables import read_lab_runs

jax.config.update("jax_enable_x64", True)
pytestmark = pytest.mark.xdist_group("erosion_fit")

GEO = ChuteGeometry(length_m=0.2, camera_m=0.1, window_m=0.025, n_cells=10)
OPTS = ChuteOptions(t_hold_max_s=30.0)  # as the command builds it from --hold-max 30: the same compiled fit
GEO_FLAGS = ["--length", "0.2", "--camera", "0.1", "--window", "0.025", "--n-cells", "10", "--hold-max", "30"]
TRUE = Rheology(mu_s=0.30, beta=0.6)
H = np.array([14.0, 18.0, 24.0, 32.0] * 2)  # h_start / d
RATE = np.array([1.0] * 4 + [3.0] * 4)  # deg/s
U_T, U_STOP = 0.05, 0.03  # m/s
SD_THETA, SD_H = 0.05, 0.1  # deg, d: the noise of the synthetic runs
D = Material().d


@pytest.fixture(scope="module")
def noisy():
    return synthetic_runs(TRUE, H, RATE, U_T, U_STOP, geometry=GEO, options=OPTS, theta_noise_deg=SD_THETA,
                          h_noise_over_d=SD_H, seed=3)


@pytest.fixture(scope="module")
def fitted(noisy):
    return fit_runs(noisy, "local", geometry=GEO, options=OPTS, start=dict(mu_s=0.27, beta=0.8))


def test_synthetic_runs_are_detected_and_stop(noisy):
    assert np.all(np.isfinite(noisy["theta_start_deg"])) and np.all(np.isfinite(noisy["h_stop_m"]))
    # thin layers start later (eq 7), deposits are thinner than the layers
    assert np.all(np.diff(noisy["theta_start_deg"][:4]) < 0)
    assert np.all(noisy["h_stop_m"] < noisy["h_start_m"])


def test_recovers_the_law_within_its_standard_errors(fitted):
    """True mu_s, beta within 3 standard errors, the standard errors sensible (positive, below 10 %
    of the value), chi2 / dof near 1 (the std columns are the true noise; this seed's noise alone
    has chi2 = 29.3 on 16 values, the fit 27.5 on 14 dof), no warning."""
    for k, true in (("mu_s", TRUE.mu_s), ("beta", TRUE.beta)):
        v, se = fitted.values[k], fitted.stderr[k]
        assert 0 < se < 0.1 * true, (k, v, se)
        assert abs(v - true) < 3 * se, (k, v, se, true)
    assert fitted.absolute_sigma
    assert 0.2 < fitted.chi2 / fitted.dof < 3.0, (fitted.chi2, fitted.dof)
    assert fitted.converged and not fitted.warnings, fitted.warnings


def test_jacobian_matches_finite_differences(fitted, noisy):
    """The fit's Jacobian (reverse mode through both events, row by row) against central
    differences of the same residuals (eps = 1e-4 relative) at the optimum. d theta_start within 1 %
    on every run (measured 0.04 %), d h_stop / d beta too (1e-7). d h_stop / d mu_s: the linear dense
    output's saw-tooth in the event time's derivative, amplified by the near cancellation of the
    state's sensitivity against dh/dt dt_stop / dp (docs/erosion-fit.md), put it 12 % off (measured
    11.9 %); with the open chute's dense output of continuous slope
    (``saint_venant.LocalQuadraticInterpolation``) it is asserted (1 %)."""
    rows, _ = data_rows(noisy)
    law = law_spec("local")
    p0 = dict(fitted.values)
    jac = np.asarray(fitted.core.jacobian).reshape(len(rows), 2, 2)  # run, (theta, h), (mu_s, beta)

    def central(rel_eps):
        fd = np.zeros_like(jac)
        for j, k in enumerate(("mu_s", "beta")):
            eps = rel_eps * p0[k]
            out = []
            for s in (1.0, -1.0):
                p = dict(p0)
                p[k] = p0[k] + s * eps
                th, h = model_runs(p, rows, law, Material(), GEO, OPTS)
                out.append(np.stack([(th - rows[:, 6]) / rows[:, 8], (h - rows[:, 7]) / rows[:, 9]], axis=1))
            fd[:, :, j] = (out[0] - out[1]) / (2 * eps)
        return np.abs(jac - fd) / np.abs(fd)

    rel = central(1e-4)
    print("relative error of d theta_start (mu_s, beta):", rel[:, 0].max(axis=0))
    print("relative error of d h_stop (mu_s, beta):", rel[:, 1].max(axis=0))
    assert np.all(rel[:, 0] < 0.01), rel[:, 0]
    assert np.all(rel[:, 1, 1] < 0.01), rel[:, 1, 1]  # d h_stop / d beta (measured 1e-7)
    # With the patch (measured): 7 runs within 0.3 % at eps = 1e-4; the 14 d run at 1 deg/s has a
    # kink of its discrete h_stop(mu_s) (a switch of the discrete solution, not located) between eps = 3e-5
    # and 3e-4: its differences are 1.11 d per unit mu_s above it, 1.3336 below (1e-5 and 3e-5 agree
    # to 1e-6), and reverse mode gives the local 1.3336. Each run must match one of the two.
    rel_fine = central(1e-5)
    assert np.all(np.minimum(rel[:, 1, 0], rel_fine[:, 1, 0]) < 0.01), (rel[:, 1, 0], rel_fine[:, 1, 0])


def test_runs_the_law_cannot_fit_give_a_warning(noisy):
    """Thick layers that start 2 deg later than thin ones (mu(I) has them start earlier, eq 7): the
    fit says it does not fit (chi2 / dof, p-value, the worst row), it does not pass silently."""
    bad = dict(noisy)
    bad["theta_start_deg"] = noisy["theta_start_deg"] + np.where(H > 20, 2.0, 0.0)
    res = fit_runs(bad, "local", geometry=GEO, options=OPTS, start=dict(mu_s=TRUE.mu_s, beta=TRUE.beta))
    assert res.chi2 / res.dof > 50
    assert any("does not fit these runs" in w and "chi2/dof" in w for w in res.warnings), res.warnings


PF_TRUE = PouliquenForterre()  # glass beads: zeta 21, 30.7, 22.2 deg, L = 0.65 mm, beta 0.136
PF_H = np.array([8.0, 12.0, 16.0, 24.0] * 2)


@pytest.fixture(scope="module")
def pf_noisy():
    return synthetic_runs(PF_TRUE, PF_H, RATE, U_T, 0.0, geometry=GEO, options=OPTS, theta_noise_deg=SD_THETA,
                          h_noise_over_d=SD_H, seed=3)


def test_pouliquen_fit_recovers_the_law_within_its_standard_errors(pf_noisy):
    """Eight runs made by the Pouliquen-Forterre model (8-24 d, 1 and 3 deg/s, u_stop = 0: the deposit
    at rest), fitted from zeta = 20.5, 31.5, 22.5 deg, L = 0.7 mm: converged, each true value within
    3 standard errors. zeta3 is the best-determined parameter (theta_start = arctan mu_s(h) plus the
    inertia of the ramp); it reaches the fit only because the ramp's solve starts at the onset angle
    in closed form (``saint_venant.rest_onset_theta``): with the onset a switch of the exact step,
    d theta_start / d zeta3 was 0 and the fit stayed at its start (chi2/dof 62). Measured: zeta1
    20.96 +- 0.11, zeta2 30.0 +- 2.1, zeta3 22.163 +- 0.041 deg, L 0.72 +- 0.22 mm, chi2 27.6 on 12
    dof (this seed's noise alone: 29.3 on 16 values)."""
    res = fit_runs(pf_noisy, "pouliquen", geometry=GEO, options=OPTS,
                   start=dict(zeta1_deg=20.5, zeta2_deg=31.5, zeta3_deg=22.5, L_m=0.7e-3))
    assert res.converged, res.warnings
    for k in ("zeta1_deg", "zeta2_deg", "zeta3_deg", "L_m"):
        v, se, true = res.values[k], res.stderr[k], getattr(PF_TRUE, k)
        assert 0 < se and abs(v - true) < 3 * se, (k, v, se, true)
    assert res.stderr["zeta3_deg"] < 0.1
    assert not any("does not fit" in w for w in res.warnings), res.warnings
    assert not any("dzeta" in w for w in res.warnings), res.warnings  # the law's angles, not the fit's differences


def test_pouliquen_theta_start_follows_zeta3():
    """d theta_start / d zeta3 by reverse mode through one run (16 d, 1 deg/s) against central
    differences (eps = 1e-3 deg): within 1e-4 (measured 1e-6), and nonzero (0.89: the onset's)."""
    r = dict(h_start_m=16 * D, rate_deg_s=1.0, u_t_m_s=U_T, u_stop_m_s=0.0, reaction_s=0.0, theta0_deg=14.3)

    def theta_start(z3):
        return model_run(r, PouliquenForterre(zeta3_deg=z3), Material(), GEO, OPTS)[0]

    fn = jax.jit(theta_start)
    g = float(jax.jit(jax.grad(theta_start))(22.2))
    fd = (float(fn(22.201)) - float(fn(22.199))) / 2e-3
    assert 0.5 < g < 1.0 and g == pytest.approx(fd, rel=1e-4), (g, fd)


def _write_runs(path, runs, drop=(), **replace):
    cols = dict(h_start_over_d=runs["h_start_m"] / D, d_m=runs["d_m"], rate_deg_s=runs["rate_deg_s"],
                u_t_m_s=runs["u_t_m_s"], theta_start_deg=runs["theta_start_deg"],
                h_stop_over_d=runs["h_stop_m"] / D, theta_start_std_deg=runs["theta_start_std_deg"],
                h_stop_std_over_d=runs["h_stop_std_m"] / D, u_stop_m_s=runs["u_stop_m_s"])
    cols.update(replace)
    names = [k for k in cols if k not in drop]
    with open(path, "w") as f:
        f.write(",".join(names) + "\n")
        for i in range(len(cols["rate_deg_s"])):
            f.write(",".join(str(cols[k][i]) if not isinstance(cols[k], str) else cols[k] for k in names) + "\n")
    return path


def test_cli_writes_the_fit(tmp_path, noisy, fitted, capsys):
    """The command on a runs.csv of the same runs (started at the API's optimum, so it takes a few
    iterations): the API's fit to within 5 % of a standard error, fit.json with every parameter, its
    _stderr, chi2, dof and the rows' residuals, fit.csv with data and model per run, fit.png."""
    data = _write_runs(tmp_path / "runs.csv", noisy)
    assert read_lab_runs(str(data))["weighted"]
    out = tmp_path / "fit"
    code = main(["erosion-fit", "--data", str(data), "--friction", "local", "--out", str(out), "--mu-s0",
                 repr(fitted.values["mu_s"]), "--beta0", repr(fitted.values["beta"]), "--u-stop", "0.03", *GEO_FLAGS])
    assert code == 0, capsys.readouterr().err
    assert sorted(os.listdir(out)) == ["fit.csv", "fit.json", "fit.png"]
    fj = json.loads((out / "fit.json").read_text())
    for k in ("mu_s", "beta"):
        assert abs(fj[k] - fitted.values[k]) < 0.05 * fitted.stderr[k]
        assert fj[f"{k}_stderr"] == pytest.approx(fitted.stderr[k], rel=0.01)
    assert fj["dof"] == 14 and fj["chi2"] == pytest.approx(fitted.chi2, rel=1e-3)
    assert len(fj["residual_theta_start"]) == 8 and len(fj["residual_h_stop"]) == 8
    assert fj["theta_repose_deg"] == pytest.approx(np.degrees(np.arctan(fj["mu_s"])))
    assert len(fj["inertia_free"]["theta_start_deg"]) == 60
    csv = (out / "fit.csv").read_text().splitlines()
    assert len(csv) == 9 and "theta_start_model_deg" in csv[0] and "h_stop_model_over_d" in csv[0]


PLAIN = dict(h_start_m=H * D, h_stop_m=0.2 * H * D, d_m=np.full(8, D), rate_deg_s=RATE, u_t_m_s=np.full(8, U_T),
             theta_start_deg=np.full(8, 18.0), theta_start_std_deg=np.full(8, 0.1), h_stop_std_m=np.full(8, 0.1 * D),
             u_stop_m_s=np.full(8, U_STOP))  # runs that read back (the bad-input cases need no model)


BAD_FILES = [  # (what to change, the name in the message)
    (dict(drop=("rate_deg_s",)), "rate_deg_s"),
    (dict(drop=("h_start_over_d",)), "h_start_m"),
    (dict(theta_start_deg=["nan"] + ["18"] * 7), "theta_start_deg"),
    (dict(theta_start_deg=["12"] * 8), "theta_start_deg"),
    (dict(h_stop_over_d=["40"] * 8), "h_stop"),
    (dict(u_t_m_s=["-1"] * 8), "u_t_m_s"),
    (dict(u_stop_m_s=["0.2"] * 8), "u_stop_m_s"),
    (dict(theta_start_std_deg=[""] + ["0.1"] * 7), "theta_start_std_deg"),
    (dict(drop=("h_stop_std_over_d",)), "h_stop_std_m"),
    (dict(rate_deg_s=["fast"] * 8), "rate_deg_s"),
]


@pytest.mark.parametrize("change,name", BAD_FILES)
def test_bad_files_exit_2_with_one_line(tmp_path, capsys, change, name):
    change = dict(change)
    drop = change.pop("drop", ())
    data = _write_runs(tmp_path / "runs.csv", PLAIN, drop=drop, **change)
    out = tmp_path / "fit"
    code = main(["erosion-fit", "--data", str(data), "--out", str(out), *GEO_FLAGS])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert name in err[0], err
    assert not out.exists()


BAD_FLAGS = [
    (["--friction", "coulomb"], "friction"), (["--n-cells", "2"], "n_cells"), (["--window", "0.001"], "window"),
    (["--camera", "0.5"], "camera"), (["--u-stop", "0"], "u_stop"), (["--mu-s0", "5"], "mu_s"),
    (["--zeta1", "20"], "zeta1"), (["--friction", "pouliquen", "--zeta3", "40"], "zeta3"),
    (["--friction", "pouliquen", "--mu-s0", "0.3"], "mu_s0"), (["--hold-max", "-1"], "hold_max"),
    (["--data", "/nonexistent/runs.csv"], "runs.csv"),
]


@pytest.mark.parametrize("flags,name", BAD_FLAGS)
def test_bad_flags_exit_2_with_one_line(tmp_path, capsys, flags, name):
    data = _write_runs(tmp_path / "runs.csv", PLAIN)
    out = tmp_path / "fit"
    code = main(["erosion-fit", "--data", str(data), "--out", str(out), *GEO_FLAGS, *flags])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    assert name in err[0], err
    assert not out.exists()


def test_unwritable_out_is_refused_before_the_fit(tmp_path, capsys):
    data = _write_runs(tmp_path / "runs.csv", PLAIN)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main(["erosion-fit", "--data", str(data), "--out", str(blocker / "fit"), *GEO_FLAGS])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and "out" in err[0], err
