"""LAMMPS (GRANULAR) as the second engine: export, run, import, and the cross-checks of issue 12.

The key check is "same trajectory": from one packing (the shared small packing tiled three
times in x: 183 grains + 18 base, stiffness / 1000, float64), with random velocities and
fresh springs, our DEM and LAMMPS run the same steps at the same dt. The tolerance comes
from our own round-off growth: the same run started from positions perturbed by 1e-16
(relative) diverges as e_self(k); the LAMMPS difference e_L(k) grows at the same rate from
a seed about 1e4 times larger (measured on the tests' packing: 4.1e3 to 1.7e4 over steps
300-790), which is gran/hooke/history's projection of the spring (module docstring of
:mod:`granular_jax.dem.lammps`). Hence e_L(k) <= 1e5 e_self(k), and the growth from step 300
on (fitted slopes of log e) matches to a factor e, up to the first step at which a contact
forms or ends in one engine only (a near-tie met 1e-7 d apart; step 791 on the tests' packing).

The statistics, protocol and MPI checks take minutes (benchmarks/bench_lammps.py
runs the same cases).
"""

import json
import os
import shutil
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax.dem import lammps as L
from granular_jax.dem.contact import contact_forces
from granular_jax.dem.integrate import initial_state_jit, run_blocks_jit
from granular_jax.dem.files import load_sim
from granular_jax.dem.measure import kinetic_energy, u_top
from granular_jax.dem.sim import new_sim
from granular_jax.dem.system import Chute, wrap_x
from granular_jax.protocol import Protocol

pytestmark = pytest.mark.skipif(shutil.which("lmp") is None, reason="LAMMPS not installed (extra [lammps])")

TILE = 3
STEPS = 1000  # positions over this many steps
COUNT_STEPS = 300  # contacts, sliding contacts, kinetic energy step by step over these
# at the limit, |F_t| = mu* |F_n| up to the round-off of F_n: k_n times the ulp of the positions
# (3e-15 d near z = 24 d, k_n = 4e4) is 1e-10 in force units
TOL = 1e-9


def tiled_sim(path, tile=TILE, seed=1, theta_deg=24.0):
    """The packing at ``path`` repeated ``tile`` times in x (base and grains), random
    velocities (0.3 sqrt(g d)) and spins (0.5 sqrt(g/d)), fresh springs, forces at t = 0
    evaluated without a spring increment (LAMMPS's setup does not advance history)."""
    prot = Protocol.constant(theta_deg)
    s0, _, _ = load_sim(path, protocol=prot)
    nb, lx = s0.chute.n_base, s0.chute.lx
    d, p = 2 * np.asarray(s0.chute.radius), np.asarray(s0.state.pos)
    pos = np.concatenate([p[:nb] + [k * lx, 0] for k in range(tile)] + [p[nb:] + [k * lx, 0] for k in range(tile)])
    diam = np.concatenate([np.tile(d[:nb], tile), np.tile(d[nb:], tile)])
    n, n_base = pos.shape[0], nb * tile
    rng = np.random.default_rng(seed)
    vel, om = np.zeros((n, 2)), np.zeros(n)
    vel[n_base:] = 0.3 * rng.standard_normal((n - n_base, 2))
    om[n_base:] = 0.5 * rng.standard_normal(n - n_base)
    chute = Chute.build(diam, n_base, tile * lx, s0.chute.lz)
    sim = new_sim(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(om), chute, s0.law, prot, s0.units, block_steps=1)
    law0 = eqx.tree_at(lambda l: l.dt, sim.law, jnp.zeros_like(sim.law.dt))
    st = sim.state
    sim = sim.replace(state=initial_state_jit(st.pos, st.vel, st.omega, st.contacts, chute, law0, prot, sim.units.time,
                                              0))
    return sim, law0


def _observe(law0):
    """Per-step observables: positions, kinetic energy, touching contacts, and the end-of-step
    springs (half table and base pairs) for the sliding test."""
    def obs(st, ch):
        c = st.contacts
        h = c.hidx
        dx = wrap_x(st.pos[:, 0][h] - st.pos[None, :, 0], ch.lx)
        dz = st.pos[:, 1][h] - st.pos[None, :, 1]
        zero = jnp.zeros_like(dx)
        touch = contact_forces(dx, dz, zero, zero, zero, c.hr_sum, c.hm_eff, c.hshear, h < ch.n, law0)[4]
        dxb = wrap_x(st.pos[c.bk, 0] - st.pos[c.bi, 0], ch.lx)
        dzb = st.pos[c.bk, 1] - st.pos[c.bi, 1]
        zb = jnp.zeros_like(dxb)
        btouch = contact_forces(dxb, dzb, zb, zb, zb, ch.radius[c.bi] + ch.radius[c.bk], zb + 1.0, c.bshear,
                                c.bi < ch.n, law0)[4]
        return dict(pos=st.pos, vel=st.vel, force=st.force, ke=kinetic_energy(st.vel, st.omega, ch),
                    n_contacts=jnp.sum(touch) + jnp.sum(btouch), hidx=h, hshear=c.hshear, bi=c.bi, bk=c.bk,
                    bshear=c.bshear)
    return obs


def _max_dev(a, b, lx):
    d = np.asarray(a) - np.asarray(b)
    d[..., 0] -= lx * np.round(d[..., 0] / lx)
    return np.max(np.abs(d), axis=(-2, -1))


def _fcrit(desc, i, j, pos, vi, vj):
    """mu* |F_n| of pairs (i, j) at positions pos with velocities vi of i and vj of j."""
    law, lx = desc["law"], desc["lx"]
    diam = np.asarray(desc["diameter"])
    n_base = desc["n_base"]
    inv_m = np.where(np.arange(desc["n"]) < n_base, 0.0, 6 / (np.pi * diam**3))
    dx = pos[j, 0] - pos[i, 0]
    dx -= lx * np.round(dx / lx)
    dz = pos[j, 1] - pos[i, 1]
    r = np.hypot(dx, dz)
    vn = ((vj[:, 0] - vi[:, 0]) * dx + (vj[:, 1] - vi[:, 1]) * dz) / r
    fn = law["k_n"] * (0.5 * (diam[i] + diam[j]) - r) - law["gamma_n"] / (inv_m[i] + inv_m[j]) * vn
    return law["mu_p"] * np.abs(fn)


def sliding_counts(desc, frame, contacts, ours):
    """Contacts at the Coulomb limit at the end of a step, k_t |s| >= mu* |F_n| (the test of
    LAMMPS's pair ``single()``, which reports min(k_t |s|, mu* |F_n|) as ``p4``), for both
    engines from their own positions, velocities and springs. F_n is evaluated as single()
    does: with i's full-step velocity and j's, except that a partner j across the periodic
    boundary is a ghost image still holding its half-step velocity (ghosts are refreshed
    only at the next step's communication), v - dt/2 F/m."""
    dt = desc["law"]["dt"]
    m = np.pi / 6 * np.asarray(desc["diameter"]) ** 3
    o = np.argsort(frame["id"])
    raw_x = frame["x"][o]
    pos, vel, _, _ = L.frames_to_state(desc, frame, None)
    f = np.stack([frame["fx"][o], frame["fy"][o]], 1)
    v_half = np.where((np.arange(desc["n"]) < desc["n_base"])[:, None], 0.0, vel - 0.5 * dt * f / m[:, None])
    keys = list(contacts)
    i, j = contacts[keys[0]].astype(int) - 1, contacts[keys[1]].astype(int) - 1
    ghost = np.abs(raw_x[i] - raw_x[j]) > 0.5 * desc["lx"]
    vj = np.where(ghost[:, None], v_half[j], vel[j])
    lmp = int(np.sum(contacts[keys[4]] >= _fcrit(desc, i, j, pos, vel[i], vj) * (1 - TOL) - TOL))
    # ours, with the same pair orientation (and ghost rule) as LAMMPS's list
    orient = {(a, b): g for a, b, g in zip(i, j, ghost)}
    h, hs = ours["hidx"], ours["hshear"]
    q, owner = np.nonzero(h < desc["n"])
    a, b, s = owner, h[q, owner], hs[q, owner]
    ok = ours["bi"] < desc["n"]
    a, b = np.concatenate([a, ours["bi"][ok]]), np.concatenate([b, ours["bk"][ok]])
    s = np.concatenate([s, ours["bshear"][ok]])
    touching = s != 0
    a, b, s = a[touching], b[touching], s[touching]
    swap = np.array([(x, y) not in orient and (y, x) in orient for x, y in zip(a, b)], bool)
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    g = np.array([orient.get((x, y), False) for x, y in zip(a, b)], bool)
    p_ours = ours["pos"]
    vj = np.where(g[:, None], ours["vel_half"][b], ours["vel"][b])
    fcrit = _fcrit(desc, a, b, p_ours, ours["vel"][a], vj)
    mine = int(np.sum(desc["law"]["k_t"] * np.abs(s) >= fcrit * (1 - TOL) - TOL))
    return mine, lmp


@pytest.fixture(scope="module")
def trajectories(small_packing, tmp_path_factory):
    sim, law0 = tiled_sim(small_packing[0])
    obs = _observe(law0)
    kw = dict(observe=obs, n_blocks=STEPS, block_steps=1, skin=sim.skin)
    _, ser, flags = run_blocks_jit(sim.state, sim.chute, sim.law, sim.protocol, sim.units.time, **kw)
    assert not any(bool(np.any(v)) for k, v in flags.items() if k != "motion")
    ser = jax.device_get(ser)
    # round-off growth: the same run from positions perturbed by 1e-16 (relative)
    rng = np.random.default_rng(2)
    st = sim.state
    pp = st.pos * (1 + 1e-16 * jnp.asarray(rng.standard_normal(st.pos.shape)))
    st2 = initial_state_jit(pp, st.vel, st.omega, st.contacts, sim.chute, law0, sim.protocol, sim.units.time, 0)
    ser2 = jax.device_get(run_blocks_jit(st2, sim.chute, sim.law, sim.protocol, sim.units.time, **kw)[1])
    out = str(tmp_path_factory.mktemp("lammps_traj"))
    duration = STEPS * float(sim.law.dt) * sim.units.time * (1 - 1e-9)
    desc = L.export(sim, out, sim.protocol, duration, sample_every=1, trace_every=1, profile_snapshots=0)
    L.run(out, progress=False)
    frames = L.read_dump(os.path.join(out, "trace.dump"))
    return dict(sim=sim, ours=ser, self=ser2, desc=desc, out=out, frames=frames,
                contacts=dict(L.read_dump(os.path.join(out, "contacts.dump"))),
                series=L.read_series(os.path.join(out, "series_run.txt")))


def test_export_is_the_same_system(trajectories):
    """The exported masses are the 3D sphere masses, and LAMMPS's step-0 observables (u_top by
    our surface definition, kinetic energy, contacts) are ours on the same state."""
    t = trajectories
    L.check_masses(t["out"])
    sim, s = t["sim"], t["series"]
    assert s["step"][0] == 0
    st = sim.state
    np.testing.assert_allclose(s["u_top"][0], float(u_top(st.pos, st.vel, sim.chute)), rtol=1e-13)
    np.testing.assert_allclose(s["ke"][0] + s["erot"][0], float(kinetic_energy(st.vel, st.omega, sim.chute)),
                               rtol=1e-13)
    with open(os.path.join(t["out"], "in.lmp")) as f:
        script = f.read()
    law = t["desc"]["law"]
    assert f"pair_style gran/hooke/history {law['k_n']!r} {law['k_t']!r} {law['gamma_n']!r} 0.0 0.5 0" in script


def test_same_trajectory(trajectories):
    """Positions agree to the round-off-growth tolerance while the engines' contacts agree (at
    least COUNT_STEPS steps); contacts, kinetic energy and sliding contacts step by step over
    the first COUNT_STEPS steps."""
    t = trajectories
    lx, desc = t["sim"].chute.lx, t["desc"]
    frames = t["frames"]
    assert [f[0] for f in frames[:3]] == [0, 1, 2] and len(frames) == STEPS + 1
    lmp_pos = np.stack([L.frames_to_state(desc, f, None)[0] for _, f in frames[1:]])
    e_l = _max_dev(lmp_pos, t["ours"]["pos"], lx)
    e_self = np.maximum(_max_dev(t["self"]["pos"], t["ours"]["pos"], lx), 1e-15)
    s = t["series"]
    # the smooth-growth claim holds while both engines have the same contacts: once a contact
    # forms or ends one step apart (positions 1e-7 d apart meet a near-tie), the difference
    # jumps (measured on one packing: first differing count at step 801, then e_L grew 870x
    # by step 999 against 35x for e_self); the comparison runs to that step, at least 300
    split = np.nonzero(np.asarray(s["n_contacts"][1:STEPS + 1]) != np.asarray(t["ours"]["n_contacts"][:STEPS]))[0]
    end = int(split[0]) if split.size else STEPS
    assert end > COUNT_STEPS
    assert e_l[0] < 1e-14  # the first step: round-off only
    assert np.all(e_l[:end] <= 1e5 * e_self[:end]), np.max(e_l[:end] / e_self[:end])
    # the growth from step 300 to ``end``: the least-squares slope of log e times the window. Both
    # e are maxima over grains, and their ratio wanders by 4x from step to step (4.1e3 to 1.7e4
    # over steps 300-790 on the tests' packing), so a two-point ratio e(end) / e(300) measures the
    # step it starts at as much as the rate (there: 3.12 against 4.38, the ratio at its peak at 299)
    k = np.arange(COUNT_STEPS, end)
    growth_l = np.polyfit(k, np.log(e_l[k]), 1)[0] * (end - COUNT_STEPS)
    growth_self = np.polyfit(k, np.log(e_self[k]), 1)[0] * (end - COUNT_STEPS)
    assert abs(growth_l - growth_self) < 1.0, (growth_l, growth_self)
    assert e_l[COUNT_STEPS - 1] < 1e-7  # d, after 300 steps
    # contacts (LAMMPS: compute contact/atom, summed / 2) and kinetic energy, step by step
    n = COUNT_STEPS
    np.testing.assert_array_equal(s["n_contacts"][1:n + 1], t["ours"]["n_contacts"][:n])
    np.testing.assert_allclose(s["ke"][1:n + 1] + s["erot"][1:n + 1], t["ours"]["ke"][:n], rtol=1e-6)
    # sliding contacts at the end of each step, from each engine's springs
    dt = desc["law"]["dt"]
    m = np.pi / 6 * np.asarray(desc["diameter"]) ** 3
    counts = []
    for k in range(n):
        step, frame = frames[k + 1]
        ours = {key: np.asarray(v[k]) for key, v in t["ours"].items() if key != "ke" and key != "n_contacts"}
        ours["vel_half"] = np.where((np.arange(desc["n"]) < desc["n_base"])[:, None], 0.0,
                                    ours["vel"] - 0.5 * dt * ours["force"] / m[:, None])
        counts.append(sliding_counts(desc, frame, t["contacts"][step], ours))
    counts = np.array(counts)
    assert counts[:, 1].min() > 5  # the test is not empty: many contacts slide
    np.testing.assert_array_equal(counts[:, 0], counts[:, 1])


def test_import_writes_the_files_of_dem_run(trajectories, tmp_path):
    """import: timeseries.csv and result.json readable by the tables' readers, LAMMPS's
    samples in SI."""
    from granular_jax.tables import read_result, read_timeseries
    t = trajectories
    res = L.import_run(t["out"], str(tmp_path / "run"))
    ts = read_timeseries(str(tmp_path / "run" / "timeseries.csv"))
    r = read_result(str(tmp_path / "run" / "result.json"))
    u = t["desc"]["units"]
    # (the CSV keeps 10 significant digits)
    np.testing.assert_allclose(ts["u_top_m_s"], t["series"]["u_top"] * u["length"] / u["time"], rtol=1e-9)
    assert r["parameters"]["engine"] == "lammps" and r["stages"] == ["steady"] and res["u_top_m_s"] > 0
    assert ts["t_s"].size == STEPS + 1
    # n_sliding is not measured inside LAMMPS: an empty optional column (studies/lammps_engine/README.md)
    assert "n_sliding" not in ts or np.all(np.isnan(ts["n_sliding"]))


def test_start_ramp_halts_inside_lammps_at_the_detection_of_dem_run(small_packing, tmp_path):
    """A start ramp at 200 deg/s from 20 deg on the small packing: fix halt stops LAMMPS at the
    first sample whose window mean reaches u_t, the sample that
    :func:`granular_jax.protocol.first_detection` finds on the same series."""
    from granular_jax.protocol import first_detection
    out = str(tmp_path / "ramp")
    prot = Protocol.start(200.0, u_t=0.02, theta0_deg=20.0)
    desc = L.export(small_packing[0], out, prot, 0.5, sample_every=20, window_s=0.002)
    L.run(out, progress=False)
    res = L.import_run(out, str(tmp_path / "run"))
    s = L.read_series(os.path.join(out, "series_run.txt"))
    ts = L.lammps_series_si(desc, s)
    first, uw = first_detection(prot, ts["t_s"], ts["u_top_m_s"], desc["window_s"])
    assert res["detected"] and int(first[0]) == len(s["t"]) - 1  # halted at the detection sample
    np.testing.assert_allclose(uw[-1], s["u_window"][-1] * desc["units"]["length"] / desc["units"]["time"],
                               rtol=1e-12)
    theta = np.rad2deg(prot.theta0 + prot.theta_dot * ts["t_s"][-1])
    np.testing.assert_allclose(res["theta_start_deg"], theta, rtol=1e-12)
    assert 20.0 < res["theta_start_deg"] < 80.0


def test_export_starts_lammps_with_the_fresh_springs_of_fresh_springs(small_packing, tmp_path):
    """The packing's springs are not exported: the data file has atoms and velocities only,
    LAMMPS's step-0 tangential forces are all zero, and its step-0 forces and torques are those
    of our engine on :func:`granular_jax.dem.lammps.fresh_springs` of the same state (the
    reference of bench_lammps.py ``--case fresh``), which zeroes exactly the springs; with the
    springs kept they differ (the packing's springs carry load)."""
    sim, _, _ = load_sim(small_packing[0])
    c = sim.state.contacts
    hs, bs = np.asarray(c.hshear), np.asarray(c.bshear)
    assert np.count_nonzero(hs) + np.count_nonzero(bs) > 20
    fr = L.fresh_springs(sim)
    fc = fr.state.contacts
    for a, b in ((sim.state.pos, fr.state.pos), (sim.state.vel, fr.state.vel), (sim.state.omega, fr.state.omega),
                 (c.nbrs.idx, fc.nbrs.idx), (c.hidx, fc.hidx), (c.bi, fc.bi), (c.bk, fc.bk)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.any(np.asarray(fc.hshear)) and not np.any(np.asarray(fc.bshear))
    np.testing.assert_array_equal(np.asarray(c.hshear), hs)  # the original is untouched

    out = str(tmp_path / "ex")
    dt_s = float(sim.law.dt) * sim.units.time
    desc = L.export(sim, out, sim.protocol, 2 * dt_s * (1 - 1e-9), sample_every=1, trace_every=1, profile_snapshots=0)
    assert desc["fresh_springs"] is True
    with open(os.path.join(out, L.DATA)) as f:
        heads = [ln for ln in f.read().splitlines() if ln and ln[0].isalpha() and not ln[0].isdigit()]
    assert [h for h in heads if not h.startswith("granular_jax")] == ["Atoms # sphere", "Velocities"]
    L.run(out, progress=False)
    step, atoms = L.read_dump(os.path.join(out, "trace.dump"))[0]
    cstep, pairs = L.read_dump(os.path.join(out, "contacts.dump"))[0]
    assert step == 0 and cstep == 0 and len(pairs[next(iter(pairs))]) > 20
    _, _, _, (_, _, ft_l) = L.frames_to_state(desc, atoms, pairs)
    assert np.all(ft_l == 0.0)
    order = np.argsort(atoms["id"])
    f_l = np.stack([atoms["fx"][order], atoms["fy"][order]], 1)
    t_l = -atoms["tqz"][order]
    law0 = eqx.tree_at(lambda l: l.dt, sim.law, jnp.zeros_like(sim.law.dt))  # LAMMPS's setup: no increment

    def ours(s):
        st = initial_state_jit(s.state.pos, s.state.vel, s.state.omega, s.state.contacts, s.chute, law0,
                               s.protocol, s.units.time, 0)
        return np.asarray(st.force), np.asarray(st.torque)

    scale = np.max(np.abs(f_l))
    f_f, t_f = ours(fr)
    np.testing.assert_allclose(f_f, f_l, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(t_f, t_l, rtol=0, atol=1e-10 * scale)
    f_k, t_k = ours(sim)
    # (at rest the spring torques are small against the largest net force: 5e-4 of it here)
    assert np.max(np.abs(t_k - t_l)) > 1e-5 * scale and np.max(np.abs(f_k - f_l)) > 1e-5 * scale


def test_cli_export_run_import_and_missing_lammps(small_packing, tmp_path, monkeypatch, capsys):
    from granular_jax.cli import main
    out, run = str(tmp_path / "ex"), str(tmp_path / "run")
    assert main(["dem", "lammps", "export", small_packing[0], "--protocol", "steady", "--angle", "24",
                 "--duration", "0.004", "--sample-every", "50", "--snapshots", "3", "--out", out]) == 0
    with open(os.path.join(out, "export.json")) as f:
        assert json.load(f)["protocol"]["protocol"] == "steady"
    assert main(["dem", "lammps", "run", out, "--quiet"]) == 0
    assert main(["dem", "lammps", "import", out, "--out", run]) == 0
    assert os.path.isfile(os.path.join(run, "profiles.csv")) and os.path.isfile(os.path.join(run, "result.json"))
    capsys.readouterr()
    assert main(["dem", "lammps", "export", small_packing[0], "--duration", "-1", "--out", out]) == 2
    assert "duration" in capsys.readouterr().err
    assert main(["dem", "lammps", "run", str(tmp_path)]) == 2
    assert "not a LAMMPS export" in capsys.readouterr().err
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setattr(sys, "executable", str(tmp_path / "python"))
    assert main(["dem", "lammps", "run", out, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "lammps" in err and err.count("\n") == 1


def _bench(*args):
    """Run benchmarks/bench_lammps.py with ``args``; its ``key: value`` lines as a dict."""
    import subprocess
    import sys
    here = os.path.dirname(os.path.abspath(__file__))
    script = os.path.join(here, "..", "..", "benchmarks", "bench_lammps.py")
    r = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, check=True)
    return dict(line.split(": ", 1) for line in r.stdout.splitlines() if ": " in line)


# A settled layer at 8 deg (h = 10 d, L_x = 40 d, stiffness / 100: packing 0 of the Fig. 3 campaign's
# settle stage, studies/dem_fig3). The steady statistics of the two engines over 0.5 s and 3 s
# (two packings of studies/dem_stiffness each) are benchmarks: benchmarks/bench_lammps.py --case steady
# and --steady, figures in studies/lammps_engine/README.md.
REST = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "data", "packing_h10_lx40_rest.npz")


def test_mpi_decomposition_changes_only_the_order_of_sums():
    """LAMMPS with 2 MPI ranks against 1 on the same packing tilted to 24 deg: the first samples
    agree to round-off (measured 1e-13 at sample 10; the layer starting to flow then amplifies it
    to percents by sample 100, as any perturbation), and the mean u_top within two standard errors."""
    kv = _bench("--case", "mpi", "--packing", REST)
    assert float(kv["mpi_u_top_rel_diff_sample_10"]) < 1e-9, kv
    assert float(kv["mpi_np2_vs_np1_diff_over_se"]) < 2.0, kv


def test_same_protocol():
    """A start ramp at 10 deg/s from rest at 8 deg on one packing: both engines detect within 0.5 deg."""
    kv = _bench("--case", "start", "--packings", "1", "--packing", REST)
    assert float(kv["theta_start_max_abs_diff_deg"]) < 0.5, kv


CAMPAIGN = dict(lx=8.0, packings=1, stiffness_scale=1000.0, duration_s=0.02, first_factor=1.0, steady_tol=1.0,
                steady_window_s=0.005, preflow_s=0.05, window_s=0.002)


def test_campaign_on_lammps_writes_the_tables_of_ours(small_packing, tmp_path):
    """``dem flow-curve / dem angles --engine lammps``: one packing, a ladder 30 -> 4 deg and a
    200 deg/s start and stop ramp on LAMMPS. runs.csv / local.csv / angles.csv validate with
    the readers ``calibrate`` and ``compare`` use; rows come in our campaign's order; each
    row's u_top is the mean of LAMMPS's own samples after half the stage (recomputed here from
    the series file); the start angle is theta0 + rate t at the halt; the pre-flow halted
    inside LAMMPS exactly when the steadiness test of ``steady.trailing_steady``, evaluated
    here on its series, first passes (at its 1000-step checks)."""
    import dataclasses

    from granular_jax.dem.flowcurve import flow_curve, start_stop_angles
    from granular_jax.dem.settings import Settings
    from granular_jax.tables import read_angles, read_local, read_runs
    sim = load_sim(small_packing[0])[0]
    st = Settings(**CAMPAIGN)
    out = str(tmp_path / "flow")
    engine = L.LammpsEngine(profile_snapshots=2)
    runs, local, kept = flow_curve([8.0], [4.0, 30.0], st, out=out, keep=True, packings={8.0: [sim]},
                                   progress=False, engine=engine)
    tab = read_runs(os.path.join(out, "runs.csv"))
    np.testing.assert_array_equal(tab["angle_deg"], [30.0, 4.0])  # descending, as ours
    assert [r["packing"] for r in runs] == [0, 0] and all(r["engine"] == "lammps" for r in runs)
    lad = os.path.join(out, "lammps", "h8_p0", "ladder")
    desc = json.load(open(os.path.join(lad, "export.json")))
    for j in range(len(runs)):
        ts = L.lammps_series_si(desc, L.read_series(os.path.join(lad, f"series_a{j}.txt")))
        w = ts["t_s"] > 0.5 * st.duration_s * (1 + 1e-12)
        sample_s = desc["sample_every"] * desc["law"]["dt"] * desc["units"]["time"]
        assert st.duration_s - sample_s < ts["t_s"][-1] <= st.duration_s  # the whole stage ran
        np.testing.assert_allclose(tab["u_top_m_s"][j], ts["u_top_m_s"][w].mean(), rtol=1e-9)
    assert runs[0]["flowing"] and runs[0]["u_top_m_s"] > 0.01
    if local:
        lc = read_local(os.path.join(out, "local.csv"))
        assert set(lc["run"].astype(int)) <= {r["run"] for r in runs if r["flowing"]}
    # angles: the stop ramps' pre-flow with a passable test (tolerance 0.3 over 5 ms windows)
    st2 = dataclasses.replace(st, steady_tol=0.3)
    rows = start_stop_angles(kept, [200.0], st2, start_theta0=20.0, u_start=0.02, out=out, progress=False,
                             engine=engine)
    assert [r["protocol"] for r in rows] == ["start", "stop"]
    start = rows[0]
    assert start["detected"] and 20.0 < start["theta_deg"] < 80.0
    res = json.load(open(os.path.join(start["lammps_dir"], "run", "result.json")))
    assert start["theta_deg"] == pytest.approx(20.0 + 200.0 * res["t_detect_s"], rel=1e-12)
    if os.path.isfile(os.path.join(out, "angles.csv")):
        read_angles(os.path.join(out, "angles.csv"))
    pre = os.path.join(out, "lammps", "h8_p0", "preflow")
    pdesc = json.load(open(os.path.join(pre, "export.json")))
    ts = L.lammps_series_si(pdesc, L.read_series(os.path.join(pre, "series_preflow.txt")))
    t, u = ts["t_s"], ts["u_top_m_s"]
    assert t[-1] < st2.preflow_s - 1e-6, "the pre-flow should halt before its limit"
    assert L.trailing_steady_series(t, u, st2.steady_window_s, st2.steady_tol, st2.u_flow)["all_steady"]
    dt_s = pdesc["law"]["dt"] * pdesc["units"]["time"]
    earlier = t <= t[-1] - 1000 * dt_s * (1 - 1e-9)
    if t[earlier][-1] >= 2 * st2.steady_window_s:  # the check before the halt: not yet steady
        assert not L.trailing_steady_series(t[earlier], u[earlier], st2.steady_window_s, st2.steady_tol,
                                            st2.u_flow)["all_steady"]
    assert rows[1]["preflow_s_used"] == pytest.approx(t[-1]) and rows[1]["ramp_start_u_top_m_s"] > 0
