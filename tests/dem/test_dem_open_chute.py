"""The open DEM chute of the laboratory protocol (granular_jax.dem.open_chute): grain accounting,
rest, the held ramp and checkpoint/resume, on one small packing (L = 24 d, h = 5 d, stiffness
/ 1000, float64) made by ``dem prepare --open``."""

import json

import numpy as np
import pytest

from granular_jax.cli import main

STIFFNESS = 1000.0  # as the small packing of conftest.py

L, H = 24.0, 5.0


@pytest.fixture(scope="module")
def open_packing(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("open") / "open.npz")
    assert main(["dem", "prepare", "--open", "--lx", f"{L:g}", "--h", f"{H:g}", "--stiffness-scale",
                 f"{STIFFNESS:g}", "--pour-s", "0.3", "--settle-s", "0.3", "--out", path]) == 0
    return path


def _load(path):
    from granular_jax.dem.files import load_sim
    return load_sim(path)[0]


def _mobile_mass(sim):
    oe = sim.open_end
    m = np.asarray(sim.chute.mass)[oe.first_mobile:]
    act = np.asarray(sim.chute.inv_mass)[oe.first_mobile:] > 0
    return m[act].sum(), m[~act].sum()


def test_fill_gives_h_at_the_camera_and_the_closed_chute_stays_exactly_at_rest(open_packing):
    """h at the camera (window mass / rho phi_ref d w) is the thickness that fixed the grain count
    (N = phi_ref L h / E[m]) to within the layer's unevenness; with the gate closed the layer
    at 14.3 deg (below its start angle) stays put, nothing is removed."""
    from granular_jax.dem.driver import advance, restart
    from granular_jax.protocol import Protocol

    sim = _load(open_packing)
    oe = sim.open_end
    h0 = float(oe.observer()(sim.state, sim.chute)["h_cam"])
    assert abs(h0 - H) < 0.1 * H, h0
    acc = oe.accounting(sim)
    assert int(acc["removed"]) == 0 and int(acc["remaining"]) == int(acc["initial"]) == sim.chute.n - oe.first_mobile
    p0 = np.array(sim.state.pos)
    sim = advance(restart(sim, Protocol.constant(14.3)), duration_s=0.03)
    act = np.asarray(sim.chute.inv_mass) > 0
    # settled: every velocity < 1e-4 m/s, so at most 4e-3 d in 0.03 s; what remains is the
    # packing's elastic rattle (measured 3e-6 d; with the gate open the layer moves by > 0.1 d)
    assert np.abs(np.asarray(sim.state.pos) - p0)[act].max() < 1e-4


def test_open_end_removes_grains_and_the_accounting_is_exact(open_packing):
    """Gate open, a fast ramp from 14.3 deg: grains leave at x = L. After every chunk remaining +
    removed = initial exactly, and the mobile mass (moving + parked) is the initial one (to the
    rounding of the sums); every
    grain still moving is upstream of the end; parked grains sit on their own sites and never
    move again."""
    from granular_jax.dem.open_chute import erosion, erosion_protocol

    sim = _load(open_packing)
    oe = sim.open_end
    n0 = sim.chute.n - oe.first_mobile
    m0 = _mobile_mass(sim)[0]
    parked_at = {}
    checks = []

    def on_chunk(s, ser):
        acc = oe.accounting(s)
        pos = np.asarray(s.state.pos)
        act = np.asarray(s.chute.inv_mass) > 0
        moving, parked = _mobile_mass(s)
        mob = np.arange(s.chute.n) >= oe.first_mobile
        for i in np.flatnonzero(mob & ~act):
            parked_at.setdefault(i, pos[i].copy())
            np.testing.assert_array_equal(pos[i], parked_at[i])
        sites = pos[mob & ~act]
        gaps = np.hypot(*(sites[:, None] - sites[None]).transpose(2, 0, 1))[np.triu_indices(len(sites), 1)]
        checks.append((int(acc["remaining"]) + int(acc["removed"]) == n0, abs(moving + parked - m0) < 1e-12 * m0,
                       bool(np.all(pos[act & mob, 0] < L)), gaps.size == 0 or gaps.min() > 1.2))

    _, res = erosion(sim, erosion_protocol(40.0, 10.0), 0.005, 0.12, on_chunk=on_chunk)
    assert checks and all(all(c) for c in checks), checks
    assert res["n_removed"] >= 5 and res["n_remaining"] + res["n_removed"] == res["n_initial"] == n0
    assert not res["detected"]  # u_t = 10 m/s is never reached


def _erosion_run(path, out=None):
    """An erosion run from 26 deg (it flows at once: detected within a few chunks, then held),
    0.06 s; with ``out``: checkpointed there one chunk after the detection, reloaded, resumed."""
    from granular_jax.dem.files import load_checkpoint, save_checkpoint
    from granular_jax.dem.open_chute import erosion, erosion_protocol

    from granular_jax.dem.files import load_sim

    ramp = erosion_protocol(5.0, 0.01, 26.0)
    sim, meta, _ = load_sim(path)
    if out is None:
        return erosion(sim, ramp, 1e-4, 0.06)

    class Stop(Exception):
        pass

    seen = []

    def on_chunk(s, ser):  # checkpoint one chunk after the detection's, then stop
        seen.append(1 in np.asarray(s.series["phase"][-1]))
        if any(seen[:-1]):
            save_checkpoint(out, s, meta)
            raise Stop

    with pytest.raises(Stop):
        erosion(sim, ramp, 1e-4, 0.06, on_chunk=on_chunk)
    sim2, meta, resume = load_checkpoint(out)
    assert sim2.open_end == sim.open_end
    assert 1 in np.concatenate(resume["series"]["phase"])  # detected and held before the checkpoint
    return erosion(sim2, ramp, 1e-4, 0.06, resume=resume)


def test_erosion_holds_at_detection_and_resumes_bit_for_bit(open_packing, tmp_path):
    """The held ramp: theta stops rising at detection (held within rate x one chunk of
    theta_start); a run checkpointed mid-way after its detection and resumed ends in the same
    state and series, bit for bit, as the run without the interruption."""
    from granular_jax.dem.open_chute import open_series_si

    full, r_full = _erosion_run(open_packing)
    assert r_full["detected"]
    s = open_series_si(full)
    after = s["t_s"] >= r_full["t_start_s"]
    chunk_s = full.max_block_steps * full.blocks_per_chunk * float(full.law.dt) * full.units.time  # longest chunk
    held = s["theta_deg"][after]
    assert np.all(held[np.argmax(held == held[-1]):] == held[-1])
    assert 0 <= r_full["theta_hold_deg"] - r_full["theta_start_deg"] <= 5.0 * chunk_s + 1e-9
    assert np.all(np.diff(s["theta_deg"][~after]) > 0)
    part, r_part = _erosion_run(open_packing, str(tmp_path / "ck.npz"))
    for k in ("pos", "vel", "omega", "force", "torque"):
        np.testing.assert_array_equal(np.asarray(getattr(full.state, k)), np.asarray(getattr(part.state, k)), k)
    np.testing.assert_array_equal(np.asarray(full.chute.inv_mass), np.asarray(part.chute.inv_mass))
    sp = open_series_si(part)
    for k in ("t_s", "theta_deg", "u_top_m_s", "h_cam_over_d", "phase", "u_x_m_s"):
        np.testing.assert_array_equal(s[k], sp[k], k)
    assert json.dumps(r_full, sort_keys=True) == json.dumps(r_part, sort_keys=True)


def test_erosion_cli_writes_the_run_and_refuses_a_periodic_packing(open_packing, small_packing, tmp_path, capsys):
    path, _ = small_packing
    assert main(["dem", "run", path, "--protocol", "erosion", "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "open" in err[0] and not (tmp_path / "bad").exists()
    out = tmp_path / "run"
    assert main(["dem", "run", open_packing, "--protocol", "erosion", "--angle", "26", "--rate", "5", "--ut", "0.01",
                 "--u-stop", "1e-4", "--duration", "0.02", "--quiet", "--out", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["detected"] and res["n_remaining"] + res["n_removed"] == res["n_initial"]
    from granular_jax.io import read_csv
    ts, xt = read_csv(str(out / "timeseries.csv")), read_csv(str(out / "surface_xt.csv"))
    assert len(ts["t_s"]) == len(xt["t_s"]) > 10 and "u_x9_m_s" in xt and "h_cam_over_d" in ts
    assert main(["dem", "plot", str(out)]) == 0 and (out / "erosion.png").is_file()
