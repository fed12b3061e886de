"""The granular-jax command line: outputs of a small sweep, and bad input -> one line, exit 2."""

import csv
import os
import shutil
import subprocess
import sys

import pytest
import xarray as xr

from granular_jax.cli import main

BAD = [
    (["sweep", "--h", "-10"], "h must be > 0"),
    (["sweep", "--h", "0"], "h must be > 0"),
    (["sweep", "--rate", "0"], "rate must be > 0"),
    (["sweep", "--protocol", "start", "--rate", "-1"], "rate must be > 0"),
    (["sweep", "--ut", "-0.1"], "u_t must be > 0"),
    (["sweep", "--mu-s", "0"], "mu_s must be > 0"),
    (["sweep", "--h", "ten"], "'ten' is not a number"),
    (["sweep", "--h", "150:10:10"], "has no values"),
    (["sweep", "--rate", "1,,2"], "empty entry"),
    (["sweep", "--phi", "1.5"], "phi must be in"),
    (["sweep", "--beta", "nan"], "beta must be finite"),
    (["sweep", "--u-stop", "-1"], "u_stop must be >= 0"),
    (["history", "--h", "-5"], "h must be > 0"),
    (["history", "--rate", "0"], "rate must be > 0"),
    (["quasi-static", "--ut", "0"], "u_t must be > 0"),
    (["sweep", "--protocol", "sideways"], "invalid choice"),
]


@pytest.mark.parametrize("argv,message", BAD)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(argv + ["--out", str(out)] if argv[0] != "quasi-static" else argv)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and message in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv,message", [
    (["rotate"], "invalid choice: 'rotate'"),
    (["sweep", "--bogus", "1"], "unrecognized arguments: --bogus"),
    (["quasi-static", "--h"], "expected one argument"),
    ([], "required: command"),
])
def test_unknown_command_or_flag_exits_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_missing_dependency_and_blow_up_exit_with_one_line(monkeypatch, capsys):
    import types

    from granular_jax.cli import continuum

    class BlowUpError(RuntimeError):  # stands in for granular_jax.dem.errors.BlowUpError (no DEM loaded here)
        pass

    monkeypatch.setitem(sys.modules, "granular_jax.dem.errors", types.SimpleNamespace(BlowUpError=BlowUpError))

    def missing(args):
        raise ModuleNotFoundError("No module named 'h5netcdf'", name="h5netcdf")

    def blow_up(args):
        raise BlowUpError("grains left the box at t = 0.1 s\n(details)")

    monkeypatch.setattr(continuum, "cmd_sweep", missing)
    assert main(["sweep"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'h5netcdf' is not installed" in err, err
    monkeypatch.setattr(continuum, "cmd_sweep", blow_up)
    assert main(["sweep"]) == 3
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "grains left the box" in err, err


def test_python_m_granular_jax_cli(tmp_path):
    """As a program the command keeps its compiled programs in $GRANULAR_JAX_CACHE (none with
    ``off``); the numbers are the same either way."""
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    for where in (str(cache), "off"):
        p = subprocess.run([sys.executable, "-m", "granular_jax.cli", "quasi-static", "--h", "10", "--rate", "10"],
                           capture_output=True, text=True, timeout=300, env=dict(env, GRANULAR_JAX_CACHE=where))
        assert p.returncode == 0, p.stderr[-2000:]
        assert "15.323" in p.stdout and "89.4" in p.stdout
        if where != "off":
            n_cached = len(list(cache.iterdir()))
            assert n_cached > 0
    assert len(list(cache.iterdir())) == n_cached  # "off" wrote nothing there
    p = subprocess.run([sys.executable, "-m", "granular_jax.cli", "sweep", "--h", "0"], capture_output=True,
                       text=True, timeout=300, env=dict(env, GRANULAR_JAX_CACHE="off"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "h must be > 0" in p.stderr


def test_quasi_static_table(capsys):
    assert main(["quasi-static", "--h", "10:30:10", "--ut", "0.1"]) == 0
    text = capsys.readouterr().out
    assert "15.323" in text  # arctan(0.274)
    assert "19.156" in text  # eq 7 at h = 10 d, u_t = 0.1 m/s
    assert "89.4" in text and "6.0" in text  # h_c at 10 deg/s, both readings


def test_console_script_small_sweep_writes_three_files(tmp_path):
    exe = shutil.which("granular-jax")
    assert exe, "the package must be installed (pip install -e .)"
    out = tmp_path / "res"
    p = subprocess.run([exe, "sweep", "--h", "10,60", "--rate", "1,10", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert sorted(os.listdir(out)) == ["figure3.png", "sweep.csv", "sweep.nc"]
    with open(out / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    assert {"protocol", "h_over_d", "rate_deg_s", "u_t_m_s", "theta_deg", "theta_qs_deg"} <= set(rows[0])
    ds = xr.open_dataset(out / "sweep.nc", engine="h5netcdf")
    row = next(r for r in rows if r["protocol"] == "stop" and r["h_over_d"] == "60" and r["rate_deg_s"] == "10")
    in_nc = float(ds.theta_stop.sel(h_over_d=60, rate_deg_s=10).squeeze())
    assert float(row["theta_deg"]) == pytest.approx(in_nc, abs=1e-8)


def test_fig4_study(tmp_path):
    out = tmp_path / "fig4"
    assert main(["sweep", "--protocol", "start", "--rate", "1", "--ut", "0.01,0.1", "--h", "10,50",
                 "--out", str(out), "--quiet"]) == 0
    assert (out / "figure4.png").exists() and (out / "sweep.csv").exists()
