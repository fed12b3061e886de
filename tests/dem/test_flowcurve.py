"""Flow curves from the DEM: tables, flags, bulk bins, the calibrate round trip, CLI input.

One tiny live campaign (h = 6 d, L_x = 6 d, 2 packings, angles 30 and 4 deg, stiffness / 3e4,
0.06 s at 30 deg, then 0.1 s at 4 deg) is shared by the tests; the physics check (mu rising with I)
uses the small table shipped in tests/data/flowcurve_small (made by the package, see the
README there), which is long enough to carry it.
"""

import dataclasses
import json
import os
import pathlib

import numpy as np
import pytest

from granular_jax.dem.flowcurve import flow_curve, start_stop_angles
from granular_jax.dem.measure import bulk
from granular_jax.dem.settings import Settings
from granular_jax.io import read_csv
from granular_jax.tables import LOCAL_COLUMNS, RUNS_COLUMNS, read_local, read_runs

# the tests share the module fixture campaign: under xdist one worker builds it (pyproject's --dist loadgroup)
pytestmark = pytest.mark.xdist_group("flowcurve")

DATA = pathlib.Path(__file__).resolve().parents[1] / "data" / "flowcurve_small"
# stages of fixed length: the top angle (30 deg, from rest: the state the momentum tests go on
# from, still accelerating) 0.06 s, the 4 deg run (from the 30 deg flow) 0.1 s, so that it has
# arrested by its last quarter: at 0.06 s its u_late was 1e-4 to 8e-3 m/s depending only on the
# summation order of the contact forces (rounding), on both sides of U_FLOW; at 0.1 s it is below
# 2e-3 m/s in each of three orders tried
SETTINGS = Settings(lx=6.0, packings=2, stiffness_scale=3e4, duration_s=0.1, first_factor=0.6, steady_tol=1.0,
                    pour_s=0.05, flow_s=0.03, settle_s=0.03, steady_window_s=0.0)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("flow"))
    runs, local, kept = flow_curve([6.0], [4.0, 30.0], SETTINGS, out=out, progress=False, keep=True)
    return out, runs, local, kept


def test_tables_structure(campaign):
    out, runs, local, _ = campaign
    assert len(runs) == 4  # 1 thickness x 2 angles x 2 packings, none dropped
    cols = read_csv(os.path.join(out, "runs.csv"))
    assert set(RUNS_COLUMNS) <= set(cols) and {"run", "flowing", "drift", "I_mean", "mu_mean"} <= set(cols)
    np.testing.assert_array_equal(cols["run"], [0, 1, 2, 3])
    np.testing.assert_array_equal(cols["angle_deg"], [30, 30, 4, 4])  # descending ladder
    np.testing.assert_array_equal(cols["packing"], [0, 1, 0, 1])
    assert np.all(cols["h_over_d"] == 6) and np.allclose(cols["d_m"], 7.5e-4)
    lc = read_csv(os.path.join(out, "local.csv"))
    assert set(LOCAL_COLUMNS) <= set(lc) and len(lc["run"]) == len(local) > 0
    flowing_runs = {r["run"] for r in runs if r["flowing"]}
    assert set(lc["run"].astype(int)) <= flowing_runs  # only flowing runs give local bins
    import xarray as xr
    ds = xr.open_dataset(os.path.join(out, "flowcurve.nc"), engine="h5netcdf")
    assert ds.sizes["run"] == 4 and ds.sizes["bin"] == len(local)
    np.testing.assert_allclose(ds["u_top_m_s"].values, cols["u_top_m_s"], rtol=1e-6)
    ds.close()
    assert json.load(open(os.path.join(out, "settings.json")))["lx"] == 6.0


def test_momentum_balance_column(campaign):
    """runs.csv's mu_minus_tan is the bulk mean mu - tan(theta); steady_momentum adds the
    momentum test |mu - tan theta| < momentum_tol to the drift test (``steady`` stays the
    drift test); an arrested run has no steady_momentum."""
    out, runs, _, _ = campaign
    for r in runs:
        if r["n_bulk_bins"] > 0:
            assert r["mu_minus_tan"] == pytest.approx(r["mu_mean"] - np.tan(np.deg2rad(r["angle_deg"])), abs=1e-12)
        assert r["steady_momentum"] == (r["steady"] and abs(r["mu_minus_tan"]) < SETTINGS.momentum_tol)
    assert not any(r["steady_momentum"] for r in runs if r["angle_deg"] == 4.0)
    tab = read_runs(os.path.join(out, "runs.csv"))
    np.testing.assert_allclose(tab["mu_minus_tan"], [r["mu_minus_tan"] for r in runs], rtol=1e-8, equal_nan=True)
    cols = read_csv(os.path.join(out, "runs.csv"))
    assert "steady_momentum" in cols


def test_flow_until_balanced_window_is_steady_measures(campaign):
    """flow_until_balanced's trailing window is the measurement steady_measure makes over the
    same window of the same run (the same state gives the same trajectory): the same profiles
    and u_top; its mu_minus_tan is the bulk mu of its profiles - tan(theta); its momentum
    balance dU/dt / (g cos theta) is the least-squares slope of the layer's mean velocity
    computed from the states themselves. A tolerance no run meets runs it to
    max_s, flagged; tolerances every run meets stop it at the first chunk that completes two
    windows, then measure_s more is measured."""
    from granular_jax.dem.batch import stack_members
    from granular_jax.dem.driver import restart
    from granular_jax.dem.steady import flow_until_balanced, steady_measure
    from granular_jax.protocol import Protocol

    _, _, _, kept = campaign
    _, top, theta = kept[6.0]

    def fresh(angle=theta):  # chunks of 5 blocks: several snapshots in the 0.015 s window (dt 2.5e-5 s)
        sim = top.replace(series={}, blocks_per_chunk=5)
        return restart(sim, stack_members([Protocol.constant(angle)] * 2))

    def mean_u(sim):  # mass-weighted mean downslope velocity of the mobile grains [internal]
        m = np.where(np.asarray(sim.chute.inv_mass) > 0, np.asarray(sim.chute.radius) ** 3, 0.0)
        return np.sum(m * np.asarray(sim.state.vel)[..., 0], -1) / np.sum(m, -1)

    _, res = flow_until_balanced(fresh(), 0.04, window_s=0.015, momentum_tol=1e-12, u_flow=0.0)
    assert res["flowed_s"] >= 0.04 * (1 - 1e-9) and not np.any(res["steady_balance"])
    assert np.isnan(res["passed_s"])
    _, ref = steady_measure(fresh(), 0.04, window_start_s=res["window_s"][0], u_flow=0.0)
    for mine, theirs in zip(res["member_profiles"], ref["member_profiles"]):
        for k in ("phi", "u", "mu", "I"):
            np.testing.assert_allclose(mine[k], theirs[k], rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(res["u_top_m_s"], ref["u_top_m_s"], rtol=2e-2)
    tan = np.tan(np.deg2rad(theta))
    for i, pr in enumerate(res["member_profiles"]):
        assert res["mu_minus_tan"][i] == pytest.approx(bulk(pr)["mu"] - tan, abs=1e-12)
    assert np.all(np.isfinite(res["mu_minus_tan_se"])) and np.all(res["mu_minus_tan_se"] > 0)
    rec = []
    # tilted on to 40 deg (tan 40 = 0.84, far above any mu of the layer), so that it accelerates
    # whatever the 30 deg state was (its mean velocity after 0.06 s from rest ranged 0.05-0.7
    # sqrt(g d) over rebuild schedules and members: this 6 x 6 d layer unjams at a random time)
    steep = 40.0
    _, whole = flow_until_balanced(fresh(steep), 0.04, window_s=0.04, momentum_tol=1e-12, u_flow=0.0,
                                   on_chunk=lambda sim, ser: rec.append((sim.time_s / sim.units.time, mean_u(sim))))
    t, u = np.array([r[0] for r in rec]), np.array([r[1] for r in rec])
    slope = np.polyfit(t, u, 1)[0] / np.cos(np.deg2rad(steep))
    assert np.all(slope > 0.05)  # a layer at 40 deg accelerates
    np.testing.assert_allclose(whole["accel_over_g_cos"], slope, rtol=1e-6)
    _, easy = flow_until_balanced(fresh(), 0.2, window_s=0.03, measure_s=0.03, momentum_tol=10.0, steady_tol=10.0,
                                  u_flow=0.0)  # chunks of about 0.01 s here
    assert np.all(easy["steady_balance"]) and 0.06 <= easy["passed_s"] < 0.09
    assert easy["flowed_s"] >= easy["passed_s"] + 0.03 * (1 - 1e-9)
    assert easy["window_s"][1] - easy["window_s"][0] == pytest.approx(0.03)


def test_flow_until_balanced_resumes_where_it_stood(campaign):
    """A run until steady cut off after a chunk and resumed from a copy of its sim and carry
    (what a checkpoint keeps) ends as the uninterrupted run: before the test passes, at the very
    chunk that passes it, and in the measurement after it; the same pass time, flowed time,
    u_top, bulk mu and momentum balance."""
    import copy

    from granular_jax.dem.batch import stack_members
    from granular_jax.dem.driver import restart
    from granular_jax.dem.steady import flow_until_balanced
    from granular_jax.protocol import Protocol

    _, _, _, kept = campaign
    _, top, theta = kept[6.0]
    kw = dict(window_s=0.03, measure_s=0.03, momentum_tol=10.0, steady_tol=10.0, u_flow=0.0)

    def fresh():
        return restart(top, stack_members([Protocol.constant(theta)] * 2))

    times = []
    _, whole = flow_until_balanced(fresh(), 0.2, **kw, on_chunk=lambda sim, ser: times.append(sim.time_s))
    n_pass = int(np.argmin(np.abs(np.array(times) - whole["passed_s"]))) + 1  # chunks up to the pass
    assert times[n_pass - 1] == whole["passed_s"] and len(times) > n_pass + 1

    class Cut(Exception):
        pass

    for n_cut in (2, n_pass, n_pass + 1):
        sim, carry, saved = fresh(), {}, {}

        def on_chunk(s, ser, n_cut=n_cut, saved=saved, carry=carry):
            if s.chunk == n_cut:
                saved["sim"] = s
                saved["carry"] = copy.deepcopy(carry)
                raise Cut

        with pytest.raises(Cut):
            flow_until_balanced(sim, 0.2, **kw, on_chunk=on_chunk, carry=carry)
        assert bool(saved["carry"]) and ("passed_s" in saved["carry"]) == (n_cut > n_pass)
        _, res = flow_until_balanced(saved["sim"], 0.2, **kw, carry=saved["carry"])
        assert res["passed_s"] == whole["passed_s"] and res["flowed_s"] == whole["flowed_s"]
        for k in ("u_top_m_s", "mu_minus_tan", "accel_over_g_cos"):
            np.testing.assert_allclose(res[k], whole[k], rtol=1e-12, atol=1e-15)
        assert np.all(res["steady_balance"])


def test_flags(campaign):
    _, runs, _, _ = campaign
    by_angle = {a: [r for r in runs if r["angle_deg"] == a] for a in (4.0, 30.0)}
    for r in by_angle[30.0]:  # accelerating at 30 deg
        assert r["flowing"] and r["u_top_m_s"] > 0.01 and r["steady"]  # steady_tol = 1 here
    for r in by_angle[4.0]:  # below the stop angle of any layer: arrested, flagged, kept
        assert not r["flowing"] and not r["steady"] and abs(r["u_late_m_s"]) < 5e-3
    for r in runs:
        assert 0.3 < r["phi"] < 0.65 and np.isfinite(r["drift"]) and r["u_top_std_m_s"] >= 0


def test_local_bulk_bins(campaign):
    _, runs, local, _ = campaign
    z = np.array([b["z_over_d"] for b in local])
    mu = np.array([b["mu"] for b in local])
    hs = {r["run"]: r["h_surface_over_d"] for r in runs}
    assert np.all(z >= 2.0 - 1e-9)  # 2 d above the base
    assert all(b["z_over_d"] <= hs[b["run"]] - 2.0 + 1e-9 for b in local)  # 2 d below the surface
    assert np.all(np.array([b["phi"] for b in local]) >= 0.3)
    # the sign of mu bin by bin is checked on the shipped table (test_shipped_table_mu_rises_with_I:
    # long enough to carry it); one bin of a few grains over these 0.06 s is noise (-0.03 to 0.72
    # measured). Here: the 30 deg layer, accelerating from rest, has a positive bulk friction
    # below tan(30 deg) on average (the momentum balance of an accelerating layer)
    assert 0.0 < np.mean(mu) < np.tan(np.deg2rad(30.0))


def test_bulk_selection_synthetic():
    z = np.arange(0.5, 20.0, 1.0)
    phi = np.where(z < 12.0, 0.55, 0.0)
    phi[z < 1.0] = 0.1
    pr = dict(z=z, phi=phi, I=np.full_like(z, 0.2), mu=np.full_like(z, 0.4), sigma_zz=np.where(phi > 0, 1.0, 0.0))
    b = bulk(pr)
    assert b["z_surface"] == 11.5
    np.testing.assert_array_equal(z[b["mask"]], [3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5])
    assert b["phi"] == pytest.approx(0.55) and b["n_bins"] == 7


def test_shipped_table_mu_rises_with_I():
    loc = read_local(str(DATA / "local.csv"))
    assert np.all(loc["mu"] > 0) and np.all(loc["I"] > 0)
    slope, icpt = np.polyfit(loc["I"], loc["mu"], 1)
    assert slope > 0.05 and 0.2 < icpt < 0.6
    lo, hi = loc["I"] < np.median(loc["I"]), loc["I"] >= np.median(loc["I"])
    assert loc["mu"][hi].mean() > loc["mu"][lo].mean() + 0.01
    runs = read_runs(str(DATA / "runs.csv"), min_points=2)
    assert runs["flowing"].sum() >= 2 and len(runs["angle_deg"]) == 12


def test_roundtrip_and_calibrate(campaign, tmp_path):
    out, runs, _, _ = campaign
    tab = read_runs(os.path.join(out, "runs.csv"))
    np.testing.assert_array_equal(tab["steady"], [r["steady"] for r in runs])
    np.testing.assert_allclose(tab["u_top_m_s"], [r["u_top_m_s"] for r in runs], rtol=1e-8)
    np.testing.assert_array_equal(tab["flowing"], [r["steady"] and r["u_top_m_s"] > 0 for r in runs])
    from granular_jax.cli import main
    cal = str(tmp_path / "cal")
    rc = main(["calibrate", "--runs", os.path.join(out, "runs.csv"), "--local", os.path.join(out, "local.csv"),
               "--loss", "local", "--out", cal])
    assert rc == 0
    c = json.load(open(os.path.join(cal, "calibration.json")))
    assert c["mu_s"] > 0 and c["beta"] > 0 and c["data"]["local_bins_used"] >= 2


def test_start_stop_angles(campaign, tmp_path):
    _, _, _, kept = campaign
    # stop ramps from a measured steady flow at the top angle (30 deg; steady_tol = 1 here, so
    # the trailing 0.02 s window passes at once once it flows)
    st = dataclasses.replace(SETTINGS, steady_window_s=0.02, preflow_s=0.3)
    rows = start_stop_angles(kept, [60.0], st, start_theta0=20.0, max_duration_s=0.3, out=str(tmp_path),
                             progress=False)
    for r in rows:
        if r["protocol"] == "stop":
            assert r["ramp_start_u_top_m_s"] > st.u_flow and 0.02 <= r["preflow_s_used"] <= 0.3
        else:
            assert np.isnan(r["ramp_start_u_top_m_s"])
    assert [r["protocol"] for r in rows] == ["start", "start", "stop", "stop"]
    assert all(r["rate_deg_s"] == 60.0 and r["h_over_d"] == 6.0 for r in rows)
    det = [r for r in rows if r["detected"]]
    assert det  # a 6 d layer starts below 50 deg and stops above 0 deg
    for r in det:
        assert (20.0 < r["theta_deg"] < 50.0) if r["protocol"] == "start" else (0.0 < r["theta_deg"] < 30.0)
    from granular_jax.tables import read_angles
    m = read_angles(str(tmp_path / "angles.csv"))
    assert len(m["theta_deg"]) == len(det)


@pytest.mark.parametrize("argv, msg", [
    (["--h", "-5"], "h must be > 0"),
    (["--angle", "26:20:1"], "has no values"),
    (["--h", "2"], "h must be >= 4"),
    (["--packings", "0"], "packings must be >= 1"),
    (["--duration", "-1"], "duration-s must be > 0"),
    (["--until-steady", "-1"], "until-steady-s must be >= 0"),
    (["--until-steady", "5", "--steady-window", "0"], "until-steady needs a steady window"),
    (["--until-steady", "5", "--engine", "lammps"], "until-steady: only with --engine ours"),
])
def test_cli_bad_input(argv, msg, tmp_path, capsys):
    from granular_jax.cli import main
    rc = main(["dem", "flow-curve", "--out", str(tmp_path / "x")] + argv)
    assert rc == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
