"""``granular-jax erosion``: bad input is one line, exit status 2 and nothing written; a tiny
run writes erosion.csv (read back by tables.read_erosion), erosion.nc, figure6.png and the
Fig. 5c history (slow: the compile alone takes about a minute; benchmarks/bench_erosion.py runs
the command end to end on its default grid)."""

import os

import numpy as np
import pytest

from granular_jax import tables
from granular_jax.cli import main


@pytest.mark.parametrize("argv, word", [
    (["--h-start", "0"], "h_start"),
    (["--h-start", "10,abc"], "h_start"),
    (["--rate", "-1"], "rate"),
    (["--ut", "0"], "u_t"),
    (["--u-stop", "0"], "u_stop"),
    (["--ut", "0.05", "--u-stop", "0.1"], "u_stop"),
    (["--camera", "1.5"], "camera"),
    (["--length", "0"], "length"),
    (["--window", "0.5", "--camera", "0.1"], "window"),
    (["--n-cells", "2"], "n_cells"),
    (["--outlet", "cliff"], "outlet"),
    (["--theta0", "95"], "theta0"),
    (["--hold-max", "0"], "hold_max"),
    (["--mu-s", "-0.1"], "mu_s"),
    (["--history", "15,1,0.1"], "history"),
    (["--history", "10,1"], "history"),
    (["--friction", "coulomb"], "friction"),
    (["--u-stop", "0"], "u_stop"),  # mu(I) never comes to rest: 0 only with pouliquen
    (["--friction", "pouliquen", "--u-stop", "-0.1"], "u_stop"),
    (["--friction", "pouliquen", "--zeta1", "0"], "zeta1"),
    (["--friction", "pouliquen", "--zeta2", "20"], "zeta2 must be > zeta1"),
    (["--friction", "pouliquen", "--zeta3", "35"], "zeta3 must be in [zeta1, zeta2]"),
    (["--friction", "pouliquen", "--zeta3", "20"], "zeta3"),
    (["--friction", "pouliquen", "--beta-pf", "0"], "beta_pf must be > 0"),
    (["--friction", "pouliquen", "--L", "0"], "L must be > 0"),
    (["--friction", "pouliquen", "--L", "5"], "L must be <= 1"),
    (["--friction", "pouliquen", "--gamma", "-1"], "gamma must be >= 0"),
    (["--reaction-s", "-0.1"], "reaction_s"),
    (["--reaction-s", "100"], "reaction_s"),
    (["--repeat", "0"], "repeat"),
    (["--repeat", "1000"], "repeat"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, argv, word):
    out = tmp_path / "out"
    assert main(["erosion", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0] and err[0].startswith("granular-jax: error:")
    assert not out.exists()


def test_out_must_not_be_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["erosion", "--out", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_tiny_run_writes_the_tables_and_figures(tmp_path):
    out = tmp_path / "out"
    rc = main(["erosion", "--h-start", "20", "--rate", "1", "--ut", "0.1", "--n-cells", "40", "--length", "0.5",
               "--camera", "0.25", "--window", "0.05", "--history", "--quiet", "--out", str(out)])
    assert rc == 0
    assert sorted(os.listdir(out)) == ["erosion.csv", "erosion.nc", "erosion_history.png", "figure6.png"]
    rows = tables.read_erosion(str(out / "erosion.csv"))
    assert rows["detected"][0] and rows["stopped"][0]
    assert rows["delta_h_over_d"][0] == pytest.approx(20 - rows["h_stop_over_d"][0])
    assert 15.3 < rows["theta_start_deg"][0] < 20 and 0 < rows["h_stop_over_d"][0] < 20
    import xarray as xr

    ds = xr.open_dataset(out / "erosion.nc", engine="h5netcdf")
    assert ds["h_over_d"].shape == (1, 160, 40)  # 60 ramp + 100 hold samples, NaN past the events
    t = ds["t_s"].values[0]
    t = t[np.isfinite(t)]
    assert len(t) > 20 and np.all(np.diff(t) > 0) and t[-1] < rows["t_stop_s"][0]


def test_pouliquen_repeated_runs_with_reaction(tmp_path):
    """--friction pouliquen --repeat 2 --reaction-s 0.25: two rows per sequence, the second from the
    first's deposit (h_initial = h_stop of run 0) and held angle; theta_start = theta_threshold +
    0.25 s x 1 deg/s; u_t measured above the threshold; u_stop 0 (rest) read back."""
    out = tmp_path / "out"
    rc = main(["erosion", "--friction", "pouliquen", "--h-start", "20", "--rate", "1", "--ut", "0.1", "--n-cells",
               "40", "--length", "0.5", "--camera", "0.25", "--window", "0.05", "--hold-max", "60", "--repeat", "2",
               "--reaction-s", "0.25", "--quiet", "--out", str(out)])
    assert rc == 0
    rows = tables.read_erosion(str(out / "erosion.csv"))
    assert list(rows["repeat"]) == [0, 1] and list(rows["friction"]) == ["pouliquen"] * 2
    assert np.all(rows["u_stop_m_s"] == 0) and np.all(rows["detected"]) and np.all(rows["stopped"])
    assert rows["h_initial_over_d"][1] == pytest.approx(rows["h_stop_over_d"][0], rel=1e-9)
    assert np.allclose(rows["theta_start_deg"], rows["theta_threshold_deg"] + 0.25, atol=1e-6)
    assert rows["theta_threshold_deg"][1] > rows["theta_start_deg"][0]
    assert np.all(rows["u_t_measured_m_s"] > 0.1)
    assert rows["zeta1_deg"][0] == 21 and rows["L_m"][0] == pytest.approx(0.65e-3)
