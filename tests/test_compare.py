"""DEM-versus-continuum comparison: grouping over packings and the continuum beside each group."""

import csv

import numpy as np
import pytest

from granular_jax import Protocol
from granular_jax.cli import main
from granular_jax.compare import compare
from granular_jax.continuum import threshold_angle

ROWS = """protocol,h_over_d,d_m,rate_deg_s,u_t_m_s,theta_deg
start,20,0.00075,1,0.1,18.0
start,20,0.00075,1,0.1,19.0
stop,20,0.00075,1,0.0007,16.0
stop,20,0.00075,1,0.0007,16.2
"""


def test_groups_and_continuum_angles(tmp_path):
    path = tmp_path / "angles.csv"
    path.write_text(ROWS)
    groups, ds = compare(str(path), h_grid=[10.0, 20.0], progress=False)
    start = next(g for g in groups if g["protocol"] == "start")
    assert start["n"] == 2 and start["mean"] == pytest.approx(18.5) and start["std"] == pytest.approx(np.sqrt(0.5))
    direct = float(threshold_angle(20 * 0.75e-3, Protocol.make("start", 1.0, 0.1)).theta_deg)
    assert start["theta_continuum_deg"] == pytest.approx(direct, abs=1e-6)
    stop = next(g for g in groups if g["protocol"] == "stop")
    direct = float(threshold_angle(20 * 0.75e-3, Protocol.make("stop", 1.0, 7e-4)).theta_deg)
    assert stop["theta_continuum_deg"] == pytest.approx(direct, abs=1e-6)


def test_hysteresis_pairs_the_packings_or_adds_the_spreads(tmp_path):
    """theta_start - theta_stop per (h, rate): over the pairs of one packing where the table
    names packings (packing 2 has no stop row: left out), else the difference of the means with
    the two stds in quadrature; its continuum value is the continuum's start minus stop angle."""
    path = tmp_path / "angles.csv"
    path.write_text("protocol,h_over_d,d_m,rate_deg_s,u_t_m_s,theta_deg,packing\n"
                    "start,20,0.00075,1,0.1,18.0,0\nstart,20,0.00075,1,0.1,19.0,1\nstart,20,0.00075,1,0.1,30.0,2\n"
                    "stop,20,0.00075,1,0.0007,16.0,1\nstop,20,0.00075,1,0.0007,16.4,0\n")
    groups, _ = compare(str(path), h_grid=[20.0], progress=False)
    start, stop, hyst = groups
    assert hyst["protocol"] == "hysteresis" and hyst["paired"] and hyst["n"] == 2
    d = np.array([18.0 - 16.4, 19.0 - 16.0])
    assert hyst["mean"] == pytest.approx(d.mean()) and hyst["std"] == pytest.approx(d.std(ddof=1))
    assert hyst["theta_continuum_deg"] == pytest.approx(start["theta_continuum_deg"] - stop["theta_continuum_deg"])
    path.write_text(ROWS)  # no packing column
    start, stop, hyst = compare(str(path), h_grid=[20.0], progress=False)[0]
    assert not hyst["paired"] and hyst["n"] == 2
    assert hyst["mean"] == pytest.approx(18.5 - 16.1)
    assert hyst["std"] == pytest.approx(np.hypot(np.sqrt(0.5), np.std([16.0, 16.2], ddof=1)))


def test_continuum_ramps_start_where_the_dem_ramps_did(tmp_path):
    """theta0_deg of the table (start tilted at once to 18 deg, stop from steady flow at
    25 deg) is used for the continuum ramps; rows of one protocol must share it."""
    path = tmp_path / "angles.csv"
    path.write_text("protocol,h_over_d,d_m,rate_deg_s,u_t_m_s,theta_deg,theta0_deg\n"
                    "start,20,0.00075,10,0.1,19.5,18\nstop,20,0.00075,10,0.0007,12.0,25\n")
    groups, _ = compare(str(path), h_grid=[20.0], progress=False)
    h = 20 * 0.75e-3
    for g, prot in ((groups[0], Protocol.make("start", 10.0, 0.1, 18.0)),
                    (groups[1], Protocol.make("stop", 10.0, 7e-4, 25.0))):
        assert g["theta_continuum_deg"] == pytest.approx(float(threshold_angle(h, prot).theta_deg), abs=1e-6)
    default = float(threshold_angle(h, Protocol.make("start", 10.0, 0.1)).theta_deg)
    assert abs(groups[0]["theta_continuum_deg"] - default) > 0.1  # the origin matters here
    path.write_text("protocol,h_over_d,d_m,rate_deg_s,u_t_m_s,theta_deg,theta0_deg\n"
                    "start,20,0.00075,10,0.1,19.5,18\nstart,20,0.00075,10,0.1,19.5,14\n")
    with pytest.raises(ValueError, match="share one theta0_deg"):
        compare(str(path), h_grid=[20.0], progress=False)


def test_cli_bad_table_exits_2_and_writes_nothing(tmp_path, capsys):
    path = tmp_path / "angles.csv"
    path.write_text("protocol,h_over_d,d_m,rate_deg_s,theta_deg\nstart,20,0.00075,1,18\n")  # no u_t_m_s
    out = tmp_path / "out"
    assert main(["compare", "--dem-angles", str(path), "--out", str(out)]) == 2
    assert "u_t_m_s" in capsys.readouterr().err and not out.exists()


def test_cli_writes_table_and_figure(tmp_path):
    path = tmp_path / "angles.csv"
    path.write_text(ROWS)
    out = tmp_path / "out"
    assert main(["compare", "--dem-angles", str(path), "--out", str(out), "--quiet"]) == 0
    with open(out / "compare.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["protocol"] for r in rows] == ["start", "stop", "hysteresis"] and "theta_continuum_deg" in rows[0]
    hyst = rows[2]
    assert float(hyst["mean"]) == pytest.approx(18.5 - 16.1) and hyst["paired"] == "false" and rows[0]["paired"] == ""
    assert float(hyst["theta_continuum_deg"]) == pytest.approx(
        float(rows[0]["theta_continuum_deg"]) - float(rows[1]["theta_continuum_deg"]), abs=1e-8)
    assert (out / "compare.png").stat().st_size > 10000


def test_cli_bad_calibration_exits_2_naming_the_key(tmp_path, capsys):
    path = tmp_path / "angles.csv"
    path.write_text(ROWS)
    cal = tmp_path / "calibration.json"
    cal.write_text('{"beta": 0.9, "mu_s_stderr": 0.01}')
    out = tmp_path / "out"
    assert main(["compare", "--dem-angles", str(path), "--calibration", str(cal), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'mu_s'" in err and str(cal) in err, err
    assert not out.exists()
