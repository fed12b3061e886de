"""`granular-jax calibrate` and `granular-jax debias`: outputs, and bad input exits 2 with
one line before anything is written."""

import json
import os

import numpy as np
import pytest

from granular_jax.cli import main

DATA = os.path.join(os.path.dirname(__file__), "data")


def test_calibrate_steady_and_local(tmp_path, capsys):
    out = tmp_path / "cal"
    rc = main(["calibrate", "--runs", f"{DATA}/runs.csv", "--local", f"{DATA}/local.csv", "--loss", "local,steady",
               "--out", str(out)])
    assert rc == 0
    cal = json.loads((out / "calibration.json").read_text())
    for k in ("mu_s", "beta", "mu_s_stderr", "beta_stderr", "loss", "iterations", "data"):
        assert k in cal
    assert cal["mu_s"] == pytest.approx(0.274, rel=1e-6) and cal["beta"] == pytest.approx(0.93, rel=1e-6)
    assert len(cal["data"]["runs_rows_used"]) == 21 and cal["data"]["runs_rows_total"] == 22
    assert (out / "calibration.png").stat().st_size > 10000
    assert "mu_s = 0.274" in capsys.readouterr().out


def _write_dem_run(root, prot="start"):
    """A DEM-like run directory: timeseries.csv (t_s, theta_deg, u_top_m_s) and result.json,
    written through granular_jax.tables as ``dem run`` writes them."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from granular_jax import Material, Protocol, Rheology
    from granular_jax.continuum import SolverOptions, surface_velocity
    from granular_jax.tables import write_result, write_timeseries

    run = root / f"run_{prot}"
    run.mkdir()
    p = Protocol.make(prot, 10.0)
    h = 20.0 if prot == "start" else 30.0
    t = np.linspace(0.0, 1.2, 65)[1:]
    u = np.asarray(surface_velocity(t, h * 7.5e-4, p, Rheology(), Material(), SolverOptions(n_cells=32)))
    theta = np.rad2deg(float(p.theta0) + float(p.theta_dot) * t)
    write_timeseries(str(run / "timeseries.csv"), dict(t_s=t, theta_deg=theta, u_top_m_s=u))
    write_result(str(run / "result.json"), dict(parameters=dict(protocol=prot, rate_deg_s=10.0),
                                                packing_meta=dict(h=h, material=dict(d=7.5e-4, phi=0.52))))
    return str(run / "timeseries.csv")


def test_calibrate_transient_from_dem_run_dirs(tmp_path):
    ts = [_write_dem_run(tmp_path, "start"), _write_dem_run(tmp_path, "stop")]
    out = tmp_path / "cal"
    rc = main(["calibrate", "--runs", f"{DATA}/runs.csv", "--timeseries", *ts, "--loss", "transient",
               "--n-cells", "32", "--out", str(out)])
    assert rc == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["mu_s"] == pytest.approx(0.274, rel=1e-5) and cal["beta"] == pytest.approx(0.93, rel=1e-5)


def test_calibrate_transient_bad_series_exits_2_naming_file_row_column(tmp_path, capsys):
    ts = _write_dem_run(tmp_path, "start")
    lines = open(ts).read().splitlines()
    lines[4] = lines[3]  # data row 4 repeats row 3's time: t_s not increasing
    open(ts, "w").write("\n".join(lines) + "\n")
    out = tmp_path / "cal"
    assert main(["calibrate", "--runs", f"{DATA}/runs.csv", "--timeseries", ts, "--loss", "transient",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and ts in err and "row 4" in err, err
    assert " t_s " in err or "'t_s'" in err, err  # the column
    assert not out.exists()


def _bad_runs(tmp_path, drop=None, steady="true"):
    lines = open(f"{DATA}/runs.csv").read().splitlines()
    head = lines[0].split(",")
    rows = [dict(zip(head, line.split(","))) for line in lines[1:]]
    keep = [h for h in head if h != drop]
    p = tmp_path / f"bad_{drop}_{steady}.csv"
    with open(p, "w") as f:
        f.write(",".join(keep) + "\n")
        for r in rows:
            r["steady"] = steady
            f.write(",".join(r[k] for k in keep) + "\n")
    return str(p)


@pytest.mark.parametrize("case, message", [
    ("missing", "missing column(s) u_top_std_m_s"),
    ("noflow", "no flowing steady runs"),
    ("loss", "loss must be local, steady, transient"),
    ("local", "loss local needs --local"),
    ("few", "fewer than the 2 parameters"),
    ("flag", "unrecognized arguments"),
])
def test_calibrate_bad_input(tmp_path, capsys, case, message):
    runs = {"missing": _bad_runs(tmp_path, drop="u_top_std_m_s"), "noflow": _bad_runs(tmp_path, steady="false")}.get(
        case, f"{DATA}/runs.csv")
    args = ["calibrate", "--runs", runs, "--out", str(tmp_path / "cal")]
    if case == "loss":
        args += ["--loss", "steady,magic"]
    if case == "local":
        args += ["--loss", "local"]
    if case == "few":
        lines = open(f"{DATA}/runs.csv").read().splitlines()
        (tmp_path / "one.csv").write_text("\n".join(lines[:2]) + "\n")
        args[2] = str(tmp_path / "one.csv")
    if case == "flag":
        args += ["--bogus"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "cal").exists()


def test_debias_cli(tmp_path, capsys):
    out = tmp_path / "deb"
    # the figure (extra solves for the curves) is exercised by the notebook test
    rc = main(["debias", "--data", f"{DATA}/angles.csv", "--n-cells", "32", "--no-figure", "--out", str(out)])
    assert rc == 0
    js = json.loads((out / "debias.json").read_text())
    assert js["mu_s"] == pytest.approx(0.3, rel=1e-5) and js["beta"] == pytest.approx(0.8, rel=1e-4)
    assert js["theta_repose_deg"] == pytest.approx(np.degrees(np.arctan(0.3)), abs=1e-3)
    assert len(js["residuals_deg"]) == 12
    from granular_jax.io import read_csv

    tab = read_csv(str(out / "debias.csv"))
    for k in ("theta_deg", "theta_model_deg", "theta_qs_deg", "bias_deg"):
        assert k in tab
    np.testing.assert_allclose(tab["bias_deg"], tab["theta_deg"] - tab["theta_qs_deg"], atol=1e-8)
    assert not (out / "debias.png").exists()


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("theta_deg", "angle"), "missing column(s) theta_deg"),
    (lambda t: t.replace(",0.1\n", ",\n", 1), "start rows need u_t_m_s"),
    (lambda t: t.replace("\n10,", "\n-10,", 1), "thickness must be finite and > 0"),
    (lambda t: t.replace(",1,start", ",-1,start", 1), "rate_deg_s must be finite and > 0"),
    (lambda t: t.replace("start,20.1", "start,120.1", 1), "theta_deg must be in (-90, 90)"),
])
def test_debias_bad_input(tmp_path, capsys, edit, message):
    text = open(f"{DATA}/angles.csv").read()
    p = tmp_path / "angles.csv"
    p.write_text(edit(text))
    assert main(["debias", "--data", str(p), "--out", str(tmp_path / "deb")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "deb").exists()


def _ngf_runs(tmp_path):
    """runs.csv of steady flows from the NGF model itself (A = 0.48; 8-20 d, 21-26 deg) with 2 % noise."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from granular_jax.calibrate import nonlocal_steady_model
    from granular_jax.rheology import Nonlocal

    ang = np.repeat(np.arange(21.0, 27.0), 3)
    hd = np.tile([8.0, 12.0, 20.0], 6)
    m = ang.size
    model = jax.jit(nonlocal_steady_model, static_argnums=(6, 7))
    u = np.asarray(model(dict(mu_s=0.274, beta=0.93, A=0.48), np.deg2rad(ang), hd * 7.5e-4, np.full(m, 7.5e-4),
                         np.full(m, 0.52), np.full(m, 9.81), Nonlocal(), 32))
    u = u * (1 + 0.02 * np.random.default_rng(7).normal(size=m))
    p = tmp_path / "runs_ngf.csv"
    lines = ["run,angle_deg,h_over_d,d_m,u_top_m_s,u_top_std_m_s,phi,steady"]
    lines += [f"{i},{a:g},{h:g},0.00075,{v:.10g},{0.02 * v:.10g},0.52,true"
              for i, (a, h, v) in enumerate(zip(ang, hd, u))]
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def test_calibrate_rheology_both_reports_ic_and_prefers_ngf(tmp_path, capsys):
    out = tmp_path / "cal"
    rc = main(["calibrate", "--runs", _ngf_runs(tmp_path), "--loss", "steady", "--rheology", "both", "--A", "0.3",
               "--out", str(out)])
    assert rc == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["model"] == "local" and cal["preferred_by_bic"] == "nonlocal"  # the top level stays mu(I)
    ngf, loc = cal["models"]["nonlocal"], cal["models"]["local"]
    assert loc["mu_s"] == cal["mu_s"] and ngf["model"] == "nonlocal" and ngf["A_fitted"]
    for k, v in (("mu_s", 0.274), ("beta", 0.93), ("A", 0.48)):
        assert abs(ngf[k] - v) < 2.5 * ngf[f"{k}_stderr"], (k, ngf[k], ngf[f"{k}_stderr"])
    assert loc["bic"] - ngf["bic"] > 10 and ngf["aic"] < loc["aic"]
    assert (out / "calibration.png").exists()
    text = capsys.readouterr().out
    assert "nonlocal: mu_s = " in text and "A = 0.4" in text and "lower BIC: nonlocal" in text


@pytest.mark.parametrize("extra, message", [
    (["--rheology", "nonlocal", "--loss", "local", "--local", f"{DATA}/local.csv"], "loss local alone does not "
     "constrain A"),
    (["--rheology", "nonlocal", "--A", "0"], "A must be > 0 as the start of the fit"),
    (["--rheology", "nonlocal", "--A", "-1", "--fix-A"], "A must be >= 0"),
    (["--rheology", "nonlocal", "--t0", "-1"], "t0 must be >= 0"),
    (["--rheology", "ngf"], "invalid choice"),
])
def test_calibrate_nonlocal_bad_input(tmp_path, capsys, extra, message):
    assert main(["calibrate", "--runs", f"{DATA}/runs.csv", "--out", str(tmp_path / "cal"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "cal").exists()
