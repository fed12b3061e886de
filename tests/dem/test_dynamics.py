"""Integrator, neighbour tables and the chute: analytic and independent checks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax.params import Contact, Material
from granular_jax.dem.integrate import energy, initial_state, run_blocks_jit
from granular_jax.dem.measure import observe, profile_sums_jit, add_sums, profiles
from granular_jax.dem.neighbors import allocate, match_dense
from granular_jax.dem.driver import advance
from granular_jax.dem.series import series_si
from granular_jax.dem.sim import new_sim
from granular_jax.protocol import Protocol
from granular_jax.dem.system import Chute, Law, Units
from granular_jax.dem.files import load_sim

MAT = Material()
U = Units.of(MAT)


def _collide(dt_ratio, n_phase=8):
    """Head-on collisions of 8 isolated equal pairs whose contact starts at 8 phases of the
    time step (the outcome depends on where the contact onset falls within a step)."""
    law = Law.from_si(Contact(), MAT, dt_ratio)
    ch = Chute.build(np.ones(2 * n_phase), 0, 10.0, 30.0)
    z = 5.0 + 2.0 * np.arange(n_phase)
    gap = 0.001 + np.arange(n_phase) / n_phase * float(law.dt)
    pos = jnp.asarray(np.stack([np.r_[np.full(n_phase, 3.0), 4.0 + gap], np.r_[z, z]], 1))
    vel = jnp.asarray(np.stack([np.r_[np.full(n_phase, 0.5), np.full(n_phase, -0.5)], np.zeros(2 * n_phase)], 1))
    c, _ = allocate(pos, ch, 0.3)
    prot = Protocol.constant(0.0)
    st = initial_state(pos, vel, jnp.zeros(2 * n_phase), c, ch, law, prot, U.time)
    nsteps = int(0.004 / law.dt)
    st, ser, fl = run_blocks_jit(st, ch, law, prot, U.time, observe, n_blocks=1, block_steps=nsteps, skin=0.3)
    assert not any(bool(fl[k]) for k in ("overflow", "stale", "nonfinite", "escaped"))
    v = np.asarray(st.vel[:, 0])
    return v[n_phase:] - v[:n_phase]  # e = -(u_j - u_i)_after / (u_j - u_i)_before, before = -1


def test_two_grain_restitution_matches_analytic():
    m_eff = 0.5 * np.pi / 6 * MAT.rho * MAT.d**3
    e_an = float(Contact().restitution(m_eff))
    assert abs(e_an - 0.57) < 0.01  # Table I: about 0.57
    e = _collide(0.1)
    assert np.abs(e - e_an).max() / e_an < 0.01  # every phase within 1 %
    # the remaining bias is first order in dt (damping uses half-step velocities):
    # the phase-averaged error shrinks as dt -> 0 (independent numpy check: -0.76 %, -0.13 %)
    e_fine = _collide(0.01)
    bias, bias_fine = e.mean() / e_an - 1, e_fine.mean() / e_an - 1
    assert abs(bias_fine) < 0.25 * abs(bias)


@pytest.mark.parametrize("dt_ratio", [0.02])
def test_frictionless_elastic_gas_conserves_energy(dt_ratio):
    """gamma_n = 0, mu* = 0: 48 grains bouncing on the base under gravity, 1e4 steps.

    Velocity Verlet conserves a shadow energy, but the linear spring has a kink at contact
    onset, so each collision leaves an O(dt^2) energy error of random sign (about 1e-3 of
    the pair's energy at dt = 0.1 t_col, 16 steps per contact; a 1D numpy check gives the
    same). Hundreds of collisions at 0.1 t_col random-walk to ~2e-4 of the total; at
    0.02 t_col the drift is far below 1e-4. The test runs at 0.02 t_col."""
    law = Law.from_si(Contact(gamma_n=0.0, mu_p=0.0), MAT, dt_ratio)
    rng = np.random.default_rng(3)
    from granular_jax.dem.prepare import make_base
    db, xb, zb = make_base(12.0, rng)
    n = 48
    xs = (np.arange(n) % 8 + 0.5) * 1.5 + rng.uniform(-0.1, 0.1, n)
    zs = 5.0 + (np.arange(n) // 8) * 1.5 + rng.uniform(-0.1, 0.1, n)
    pos = jnp.asarray(np.concatenate([np.stack([xb, zb], 1), np.stack([xs, zs], 1)]))
    vel = jnp.asarray(np.concatenate([np.zeros((len(db), 2)), rng.normal(0, 2.0, (n, 2))]))
    from granular_jax.dem.prepare import truncated_gaussian
    ch = Chute.build(np.concatenate([db, truncated_gaussian(rng, n)]), len(db), 12.0, 60.0)
    sim = new_sim(pos, vel, jnp.zeros(ch.n), ch, law, Protocol.constant(0.0), U, skin=0.5, block_steps=20,
                  blocks_per_chunk=50, max_block_steps=20)  # 1000-step chunks
    e0 = float(energy(sim.state, ch, law, 0.0))
    es = []
    for _ in range(10):
        sim = advance(sim, 1)
        es.append(float(energy(sim.state, ch, law, 0.0)))
    assert int(sim.state.step) == 10000
    assert max(abs(e - e0) for e in es) / e0 < 1e-4


def test_history_follows_the_pair_not_the_slot():
    old_idx = jnp.array([[1, 2, 3], [0, 3, 3], [0, 3, 3]])
    old_s = jnp.array([[0.1, 0.2, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    new_idx = jnp.array([[2, 3, 1, 3], [3, 0, 3, 3], [3, 3, 3, 0]])  # permuted, wider table
    new_s = match_dense(old_idx, old_s, new_idx)
    np.testing.assert_array_equal(new_s, [[0.2, 0, 0.1, 0], [0, 0.1, 0, 0], [0, 0, 0, 0.2]])


def _advance_copy(path, n_chunks, **kw):
    sim, meta, _ = load_sim(path, **{k: v for k, v in kw.items() if k in ("protocol",)})
    if kw.get("tight"):  # capacities = current occupancy: the flow will overflow them
        c, _ = allocate(sim.state.pos, sim.chute, sim.skin, capacity_multiplier=1.0, old=sim.state.contacts)
        sim = sim.replace(state=eqx.tree_at(lambda s: s.contacts, sim.state, c))
    sim = sim.replace(**{k: v for k, v in kw.items() if k in ("block_steps", "blocks_per_chunk", "max_block_steps")})
    if "capacity" in kw:
        c, _ = allocate(sim.state.pos, sim.chute, sim.skin, old=sim.state.contacts, min_capacity=kw["capacity"],
                        exact=True, check=False)
        sim = sim.replace(state=eqx.tree_at(lambda s: s.contacts, sim.state, c))
    return advance(sim, n_chunks)


def test_history_continuous_across_forced_rebuilds(small_packing):
    """The settled layer at 8 deg is held by sticking contacts (springs loaded). Rebuilding
    the tables every step (400 rebuilds) must give the same trajectory as rebuilding every
    20 steps. Both run 20-block chunks, the packing's: the chunk compiled for it is reused."""
    path, _ = small_packing
    a = _advance_copy(path, 20, block_steps=1, max_block_steps=1)
    b = _advance_copy(path, 1, block_steps=20)
    assert int(a.state.step) == int(b.state.step) == 400 and a.blocks_per_chunk == b.blocks_per_chunk == 20
    sa, sb = np.asarray(a.state.contacts.shear), np.asarray(b.state.contacts.shear)
    assert np.abs(sb).max() > 0  # springs are loaded
    # same pairs in the same slots (same positions, same capacity) -> same springs
    np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-12 * np.abs(sb).max())
    np.testing.assert_allclose(np.asarray(a.state.pos), np.asarray(b.state.pos), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.state.force), np.asarray(b.state.force), rtol=1e-9,
                               atol=1e-9 * np.abs(np.asarray(b.state.force)).max())


def test_overflow_reallocates_and_redoes_the_chunk():
    """Pouring: the loose lattice has few neighbours, the deposit many. A table sized to the
    lattice (multiplier 1.0) overflows and is reallocated; the trajectory equals that of a
    run with ample capacity from the start, to rounding: the row sums run over different
    padding. A pour is chaotic (rounding differences grow ~1e3-fold per 1000 steps, also
    between two ample runs of different widths), so the comparison covers 4000 steps, in
    which the tight table is reallocated twice."""
    from granular_jax.dem.prepare import build_chute
    law = Law.from_si(Contact(), MAT, 0.1, 1000.0)
    ch, pos = build_chute(8, 8, 1)
    rng = np.random.default_rng(2)
    vel = jnp.asarray(np.where(np.arange(ch.n)[:, None] >= ch.n_base, rng.normal(0, 0.3, (ch.n, 2)), 0.0))
    out = []
    for cap in (None, (20, 60, 12)):
        sim = new_sim(pos, vel, jnp.zeros(ch.n), ch, law, Protocol.constant(0.0), U, min_capacity=cap,
                      max_block_steps=50)  # 1000-step chunks
        if cap is None:
            c, _ = allocate(pos, ch, sim.skin, capacity_multiplier=1.0)
            sim = sim.replace(state=eqx.tree_at(lambda s: s.contacts, sim.state, c))
        out.append(advance(sim, 4))
    tight, ample = out
    assert tight.n_realloc >= 1 and ample.n_realloc == 0
    assert int(tight.state.step) == int(ample.state.step) == 4000
    assert tight.state.contacts.capacity[0] < ample.state.contacts.capacity[0]
    np.testing.assert_allclose(np.asarray(tight.state.pos), np.asarray(ample.state.pos), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tight.state.vel), np.asarray(ample.state.vel), rtol=0, atol=1e-7)


def test_static_layer_sigma_zz_balances_weight(small_packing):
    path, _ = small_packing
    sim, _, _ = load_sim(path)
    edges = jnp.arange(0.0, 16.0, 1.0)
    s = None
    for _ in range(3):
        sim = advance(sim, 1)
        s = add_sums(s, profile_sums_jit(sim.state, sim.chute, sim.law, edges))
    pr = profiles(jax.device_get(s), np.asarray(edges), sim.chute.lx, np.deg2rad(8.0))
    z = pr["z"]
    top = float(np.max(np.asarray(sim.state.pos[:, 1])))
    bulk = (z > 3.5) & (z < top - 2.0)
    assert bulk.sum() >= 3
    rel = np.abs(pr["sigma_zz"][bulk] - pr["weight_above"][bulk]) / pr["weight_above"][bulk]
    assert rel.max() < 0.03, rel
    assert np.abs(pr["u"][bulk]).max() * U.velocity < 1e-3


def test_rest_at_8_deg_and_flow_at_24(small_packing):
    """The settled layer stays at rest at 8 deg; at 24 deg the layer flows: checked on the
    24 deg stage of the preparation (the poured layer, 0.2 s, mean u_top of its second
    half). A settled h = 8 d layer is denser and its theta_start is above 24 deg (thin
    layers start late: this packing stays at rest at 24 deg and flows at 26 deg), so
    tilting the settled layer to 24 deg is not a flow test at this size."""
    path, info = small_packing
    assert info["flow_s"] >= 0.2 * (1 - 1e-9)  # a stage runs to its simulated time
    assert info["flow_u_top_m_s"] > 0.05
    sim, _, _ = load_sim(path, protocol=Protocol.constant(8.0))
    sim = advance(sim, duration_s=0.2)
    s = series_si(sim)
    assert s["t_s"][-1] >= 0.2 * (1 - 1e-9)
    assert np.abs(s["u_top_m_s"]).max() < 1e-3


@pytest.mark.parametrize("p_true", [1.0, 1.5, 2.0])
def test_bagnold_fit_recovers_the_exponent_through_a_dilute_surface(p_true):
    """Synthetic profile: phi = 0.6 falling to 0 over ~1 d at z = 22 d (tanh), a slip
    velocity, u = u_s - A X^p with X the exact overburden depth
    X = (w/2) ln(1 + exp(-2 (z - c)/w)); the fit (midpoint-rule depth from the binned phi)
    recovers p and u_s."""
    from granular_jax.dem.measure import bagnold_fit
    z = np.arange(0.5, 30.0, 1.0)
    c, w = 22.0, 0.8
    phi = np.where(z > 1.5, 0.3 * (1 - np.tanh((z - c) / w)), 0.0)
    X = 0.5 * w * np.log1p(np.exp(-2 * (z - c) / w))
    u = 1.2 - 0.9 * (X / 20.0) ** p_true
    f = bagnold_fit(z, u, phi, z_base=1.5)
    assert abs(f["p"] - p_true) < 0.02, f
    assert abs(f["u_s"] - 1.2) < 0.01 and f["r2"] > 0.999
    assert abs(f["H"] - np.sum(phi) / 0.6) < 1e-9  # all the mass lies above the base bin


BAGNOLD_CASE = dict(h=20.0, lx=20.0, stiffness=1000.0, members=2, duration_s=4.0)
BAGNOLD_TOL = 0.15  # on the exponent p (3/2 +- 0.15)


def test_steady_profile_at_24_deg_is_bagnold():
    """Steady flow at 24 deg on the small chute (h = 20 d, L_x = 20 d, stiffness / 1000, two
    poured packings as one vmapped batch, 4 s; the window is the second half).
    Fit (:func:`granular_jax.dem.measure.bagnold_fit`): u = u_s - A x^p over 20-80 % of the
    overburden depth x on the ensemble profile; Bagnold: p = 3/2. MEASURED on this very case
    (studies/dem_steady/dem_steady.py, 2026-12-14): steady (drift 2 %), u_top 0.768 m/s, p = 1.424,
    r^2 0.9999; the test takes about 6 min. (The earlier fit, log-log against
    h - z with u read at the half-phi surface, gives 1.27 on this same profile: the dilute
    top layer moves 0.03 m/s faster than the fitted u_s and bent it.) The same case runs in
    studies/dem_steady/dem_steady.py (``bagnold_exponent_24deg_k1000``)."""
    from granular_jax.dem.prepare import pour
    from granular_jax.dem.measure import bagnold_fit
    from granular_jax.dem.batch import ensemble_steady
    c = BAGNOLD_CASE
    law = Law.from_si(Contact(), MAT, 0.1, c["stiffness"])
    sims = [pour(c["h"], c["lx"], s, law, U, pour_s=0.4, log=lambda m: None)[0] for s in range(c["members"])]
    r = ensemble_steady(sims, 24.0, c["duration_s"])
    assert np.all(r["steady"]), r["drift"]
    pr = r["profiles"]
    f = bagnold_fit(pr["z"], pr["u"], pr["phi"], 1.5)
    assert abs(f["p"] - 1.5) < BAGNOLD_TOL, f
    assert f["r2"] > 0.99


def test_preflow_that_does_not_steady_fails_naming_the_limit_and_drift(small_packing):
    """A ramp never starts from an unsteady flow: the settled packing at 8 deg does not flow,
    so the pre-flow hits its limit and raises NotSteadyError naming it and the drift."""
    from granular_jax.dem.errors import NotSteadyError
    from granular_jax.dem.protocol_run import run_protocol
    path, _ = small_packing
    sim, _, _ = load_sim(path)
    msg = r"not steady within its limit of 0\.05 s: the drift .*\(tolerance 0\.05\)"
    with pytest.raises(NotSteadyError, match=msg):
        run_protocol(sim, Protocol.stop(10.0, 7e-4, 8.0), 1.0, preflow_s=0.05, steady_window_s=0.02)


STOP_CASE = dict(h=8.0, lx=16.0, stiffness=1e4, seed=0, theta0=25.0, rate=10.0, window_s=1.0, extra_s=0.6)
STOP_TOL_DEG = 3.5  # |theta_stop(steady pre-flow) - theta_stop(pre-flow forced longer)|
START_U_RTOL = 0.15  # the ramps start from the same measured steady u_top


def test_stop_angle_does_not_depend_on_the_preflow_once_steady():
    """``dem run --protocol stop`` flows at its start angle until the steadiness test passes
    (drift of u_top between the halves of the trailing 1 s < 5 %, the default window), then ramps. Two runs
    from one poured packing (h = 8 d, L_x = 8 d, stiffness / 1e4, float64), 25 deg, -10
    deg/s (L_x = 16 d since 2026-12-18, see below): A stops its pre-flow when steady (after T), B
    is forced to flow T + 0.6 s. Both
    ramps start from the measured steady u_top (within 15 %) and their stop angles agree
    within 3.5 deg.

    The tolerance is the packing-to-packing scatter, MEASURED on this case (2026-12-16,
    run_protocol as here, poured seeds 0-3): with the 1 s window (steady after 1.0-1.8 s)
    theta_stop = 19.0, 17.1, 16.4, 17.4 deg, with a 0.5 s window 15.5, 18.1, 16.3, 16.1 deg:
    standard deviation 1.1 deg both ways, so two independent stops differ by 1.6 deg (rms):
    3.5 deg is 2.2 of that (a thin 8 d layer stops intermittently; one realisation per run).
    Steady u_top at the ramp start: 0.19-0.24 m/s over packings. With a 0.5 s window this
    packing passed the test at 0.75 s while still accelerating (0.205 m/s, then
    0.241 m/s at 1.5 s: 18 % apart, the test failed here); with the 1 s window and the new
    kernel (ddc2bb1) it passed at 1.05 s at 0.158 m/s while B went on to 0.251 m/s: the
    steadiness test now also compares the last two windows' means (trailing_steady), and
    the window is 1 s, as the default. (The angles above were measured with the one-window
    test.) L_x = 8 d was too narrow for the test to be decided by the physics: its u_top
    fluctuates by 5-40 % between 0.5 s halves (2026-12-18, two rebuild schedules, seed 0), so
    whether the test passed within the 5 s limit was luck (with the affine motion bound, a
    different realisation, it did not); at L_x = 16 d it passes after 2.5-3 s in both. The
    tolerance stays the scatter measured at 8 d (twice as many grains scatter less)."""
    from granular_jax.dem.prepare import pour
    from granular_jax.dem.protocol_run import run_protocol
    c = STOP_CASE
    law = Law.from_si(Contact(), MAT, 0.1, c["stiffness"])
    base, _ = pour(c["h"], c["lx"], c["seed"], law, U, pour_s=0.3, log=lambda m: None)
    prot = Protocol.stop(c["rate"], 7e-4, c["theta0"])
    kw = dict(preflow_s=5.0, steady_window_s=c["window_s"])
    _, a = run_protocol(base, prot, 4.0, **kw)
    _, b = run_protocol(base, prot, 4.0, preflow_min_s=a["preflow_s_used"] + c["extra_s"], **kw)
    assert a["stages"] == b["stages"] == ["preflow", "ramp"]
    assert c["window_s"] <= a["preflow_s_used"] < b["preflow_s_used"] - c["extra_s"] + 1e-3
    assert a["preflow_drift"] < 0.05 and b["preflow_drift"] < 0.05
    assert abs(b["ramp_start_u_top_m_s"] / a["ramp_start_u_top_m_s"] - 1) < START_U_RTOL, (a, b)
    assert a["detected"] and b["detected"]
    assert abs(a["theta_stop_deg"] - b["theta_stop_deg"]) < STOP_TOL_DEG, (a, b)
