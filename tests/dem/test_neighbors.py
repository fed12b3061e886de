"""The staleness bound of the neighbour tables (integrate.motion_ratio): whenever it says the
tables are fresh (ratio <= 1), every pair in contact at the displaced positions is in the
tables built at the reference positions; and it catches motions that break them."""

import jax.numpy as jnp
import numpy as np

from granular_jax.dem.integrate import motion_ratio
from granular_jax.dem.files import load_sim
from granular_jax.dem.neighbors import allocate

SKIN = 0.3


def _touching(pos, chute):
    """All touching pairs (i < j, at least one mobile) by brute force, x periodic."""
    p = np.asarray(pos)
    r = np.asarray(chute.radius)
    d = p[None, :, :] - p[:, None, :]
    d[..., 0] -= chute.lx * np.round(d[..., 0] / chute.lx)
    dist = np.sqrt((d**2).sum(-1))
    mob = np.arange(chute.n) >= chute.n_base
    i, j = np.nonzero((dist < r[:, None] + r[None, :]) & np.triu(np.ones_like(dist, bool), 1)
                      & (mob[:, None] | mob[None, :]))
    return set(zip(i.tolist(), j.tolist()))


def _table_pairs(c, n):
    idx = np.asarray(c.nbrs.idx)
    pairs = {(min(i, j), max(i, j)) for i in range(n) for j in idx[i] if j < n}
    pairs |= {(min(i, k), max(i, k)) for i, k in zip(np.asarray(c.bi), np.asarray(c.bk)) if i < n}
    return pairs


def _layer_tables(path):
    """(chute, pos, the pairs of the tables built at pos, mobile mask, z, largest mobile radius)."""
    chute, pos = _layer(path)
    c, _ = allocate(pos, chute, SKIN)
    mob = np.arange(chute.n) >= chute.n_base
    return chute, pos, _table_pairs(c, chute.n), mob, np.asarray(pos[:, 1]), float(np.asarray(chute.radius)[mob].max())


def _layer(path):
    sim = load_sim(path)[0]  # a settled packing (dense: many contacts)
    return sim.chute, sim.state.pos


def test_fresh_tables_hold_every_contact_under_shear_and_drift(small_packing):
    """Shear (displacement growing with height, up to 0.85 d: 5.7 times the usual skin/2
    bound's allowance at the top), a common drift, and random jitter: wherever the bound
    stays <= 1 no contact is missed; scaled until it exceeds 1, it reports stale."""
    chute, pos = _layer(small_packing[0])
    c, _ = allocate(pos, chute, SKIN)
    assert len(_touching(pos, chute)) > 50
    rng = np.random.default_rng(0)
    mob = np.arange(chute.n) >= chute.n_base
    z = np.asarray(pos[:, 1])
    base = np.stack([0.5 * SKIN * 0.95 * 2 * (z - z[mob].min()) / np.ptp(z[mob]), np.zeros_like(z)], 1)
    jitter = rng.normal(0, 0.02, pos.shape)
    checked = 0
    for scale in np.linspace(0.1, 3.0, 16):
        disp = np.where(mob[:, None], scale * (base + jitter), 0.0)
        new = pos + jnp.asarray(disp)
        new = new.at[:, 0].set(jnp.mod(new[:, 0], chute.lx))
        r = float(motion_ratio(new, pos, chute, SKIN))
        if r <= 1.0:
            assert _touching(new, chute) <= _table_pairs(c, chute.n)
            checked += 1
    assert checked >= 5 and r > 1.0  # the largest motion is flagged


def test_rigid_drift_near_the_base_is_stale(small_packing):
    """A common translation of skin is invisible to the grain-grain bound but not to the
    base: grains resting on the (fixed) base then reach base grains missing from the table."""
    chute, pos = _layer(small_packing[0])
    mob = np.arange(chute.n) >= chute.n_base
    new = pos + jnp.asarray(np.where(mob[:, None], [1.05 * SKIN, 0.0], 0.0))
    assert float(motion_ratio(new, pos, chute, SKIN)) > 1.0
    small = pos + jnp.asarray(np.where(mob[:, None], [0.9 * SKIN, 0.0], 0.0))
    assert float(motion_ratio(small, pos, chute, SKIN)) < 1.0


def test_affine_shear_bound_is_exact_and_holds_every_contact(small_packing):
    """The affine-field bound: a pure shear d = b (z - z_lo) x of the rebuild heights gives the
    grain-grain ratio (b R_max) / ((1 - b) skin/2) exactly, whatever the top's displacement
    (here up to 2.4 skin relative to the bottom, which the common-shift bound rejects); with
    jitter added, every accepted configuration keeps every contact in the tables."""
    chute, pos, table, mob, z, r_max = _layer_tables(small_packing[0])
    zlo = z[mob].min()
    rng = np.random.default_rng(3)
    jitter = rng.normal(0, 1.0, pos.shape)
    accepted_far = 0
    for b in (0.02, 0.05, 0.08, 0.1):
        shear = np.where(mob[:, None], np.stack([b * (z - zlo), np.zeros_like(z)], 1), 0.0)
        new = pos + jnp.asarray(shear)
        new = new.at[:, 0].set(jnp.mod(new[:, 0], chute.lx))
        expect = max(b * r_max / ((1 - b) * 0.5 * SKIN), _base_ratio(shear, pos, chute))
        np.testing.assert_allclose(float(motion_ratio(new, pos, chute, SKIN)), expect, rtol=1e-4)
        for amp in (0.002, 0.01, 0.03):
            disp = shear + np.where(mob[:, None], amp * jitter, 0.0)
            new = pos + jnp.asarray(disp)
            new = new.at[:, 0].set(jnp.mod(new[:, 0], chute.lx))
            if float(motion_ratio(new, pos, chute, SKIN)) <= 1.0:
                assert _touching(new, chute) <= table
                accepted_far += np.ptp(disp[mob, 0]) > 1.5 * SKIN
    assert accepted_far >= 3


def _base_ratio(disp, pos, chute):
    """The grain-base term of motion_ratio (numpy): max |d_i| / max(skin, z_i0 - base top - R_i)."""
    mob = np.arange(chute.n) >= chute.n_base
    z, r = np.asarray(pos[:, 1]), np.asarray(chute.radius)
    top = float((z + r)[~mob].max())
    lim = np.maximum(SKIN, z - top - r)
    return float(np.max(np.hypot(*np.asarray(disp)[mob].T) / lim[mob]))


def _affine_ratio(disp, pos, chute):
    """The affine-field grain-grain ratio alone (numpy, as in motion_ratio): the bound a cubic
    field improves on."""
    mob = np.arange(chute.n) >= chute.n_base
    z0, d = np.asarray(pos[:, 1])[mob], np.asarray(disp)[mob]
    zc = z0 - z0.mean()
    b = (zc @ d) / (zc @ zc)
    res = d - zc[:, None] * b
    res = res - 0.5 * (res.max(0) + res.min(0))
    e, bb = np.sqrt((res**2).sum(1)).max(), np.hypot(*b)
    r_max = float(np.asarray(chute.radius)[mob].max())
    return (bb * r_max + e) / (1 - bb) / (0.5 * SKIN) if bb < 0.5 else np.inf


def test_bagnold_displacement_keeps_every_contact_past_the_affine_bound(small_packing):
    """The cubic-field bound: a pure cubic field of the rebuild heights gives the ratio
    (L R_max) / ((1 - L) skin/2) exactly (L its largest slope); a Bagnold profile's displacement,
    A (1 - (1 - z/h)^{3/2}), with jitter, is accepted at amplitudes the affine bound rejects
    (its curvature), and every accepted configuration keeps every contact in the tables."""
    chute, pos, table, mob, z, r_max = _layer_tables(small_packing[0])
    base_top = float((z + np.asarray(chute.radius))[~mob].max())
    near = mob & (z < base_top + r_max + 4 * SKIN)
    lo, hi = z[mob].min(), z[mob].max()
    zeta = np.clip((z - lo) / (hi - lo), 0.0, 1.0)

    def ratio(disp):
        new = pos + jnp.asarray(np.where(mob[:, None], disp, 0.0))
        return float(motion_ratio(new.at[:, 0].set(jnp.mod(new[:, 0], chute.lx)), pos, chute, SKIN)), new

    def base_term(disp):
        return _base_ratio(disp, pos, chute)

    def shift_ratio(disp):  # the common-shift bound alone
        d = disp[mob]
        return np.sqrt((((d - 0.5 * (d.max(0) + d.min(0))) ** 2).sum(1)).max()) / (0.5 * SKIN)

    used_cubic = 0
    for amp in (0.5, 1.0, 2.0):  # top displacement [d] (< L_x / 2: x wraps); the slope is largest at the top
        disp = np.stack([amp * zeta**3, np.zeros_like(z)], 1)
        lip = 3 * amp / (hi - lo)
        cubic = lip * r_max / ((1 - lip) * 0.5 * SKIN) if lip < 0.5 else np.inf
        grain = min(cubic, _affine_ratio(disp, pos, chute), shift_ratio(disp))
        np.testing.assert_allclose(ratio(disp)[0], max(grain, base_term(disp)), rtol=2e-3)
        used_cubic += grain == cubic
    assert used_cubic >= 1
    rng = np.random.default_rng(5)
    jitter = rng.normal(0, 1.0, pos.shape)
    past_affine = 0
    z_far = z[near].max()  # the profile from above the grains the base bound watches (else it decides)
    prof = 1 - (1 - np.clip((z - z_far) / (hi - z_far), 0.0, 1.0)) ** 1.5
    for amp in np.linspace(0.2, 2.0, 19):
        for jit in (0.0, 0.002):
            disp = np.stack([amp * prof, np.zeros_like(z)], 1) + jit * jitter
            disp = np.where(mob[:, None], disp, 0.0)
            r, new = ratio(disp)
            assert r <= _affine_ratio(disp, pos, chute) * (1 + 1e-6) or r <= base_term(disp) * (1 + 1e-6)
            if r <= 1.0:
                assert _touching(new, chute) <= table
                past_affine += _affine_ratio(disp, pos, chute) > 1.0
    assert past_affine >= 3
    # a compaction toward the base, growing with height: the base term lets the upper grains move
    # by up to their height above the base's reach; every accepted configuration keeps its contacts
    accepted_far = 0
    for amp in np.linspace(0.1, 2.0, 12):
        disp = np.where(mob[:, None], np.stack([np.zeros_like(z), -amp * zeta], 1) + 0.002 * jitter, 0.0)
        r, new = ratio(disp)
        np.testing.assert_array_less(_base_ratio(disp, pos, chute) - 1e-9, r)
        if r <= 1.0:
            assert _touching(new, chute) <= table
            accepted_far += amp > 4 * SKIN
    assert accepted_far >= 1


def test_flowing_layer_keeps_every_contact_with_the_driver_schedule(small_packing):
    """Real dynamics: the settled layer flowing at 30 deg under the driver's block schedule
    (blocks sized by the motion bound). At the end of every chunk (its last block's tables, the
    positions block_steps after their rebuild) every touching pair is in the tables, including
    chunks whose motion the common-shift bound alone would call stale. Chunks of 4 blocks, so
    that 60 of the 240 blocks are checked (which blocks outgrow the common shift depends on
    the trajectory, chaotic at the rounding level)."""
    from granular_jax.dem.integrate import motion_ratio
    from granular_jax.dem.driver import advance
    from granular_jax.dem.system import wrap_x
    from granular_jax.protocol import Protocol

    sim = load_sim(small_packing[0], protocol=Protocol.constant(30.0))[0].replace(blocks_per_chunk=4)
    mob = np.asarray(sim.chute.inv_mass) > 0
    seen = dict(chunks=0, beyond_shift=0)

    def check(s, _):
        c, pos, ch = s.state.contacts, s.state.pos, s.chute
        assert float(motion_ratio(pos, c.ref_pos, ch, s.skin)) <= 1.0
        assert _touching(pos, ch) <= _table_pairs(c, ch.n)
        d = np.array(pos - c.ref_pos)
        d[:, 0] = np.asarray(wrap_x(jnp.asarray(d[:, 0]), ch.lx))
        shift = 0.5 * (d[mob].max(0) + d[mob].min(0))
        seen["beyond_shift"] += np.sqrt(((d[mob] - shift) ** 2).sum(1)).max() / (0.5 * s.skin) > 1.0
        seen["chunks"] += 1

    advance(sim, 60, on_chunk=check)
    assert seen["chunks"] == 60 and seen["beyond_shift"] >= 3, seen


def test_packings_of_one_size_law_share_the_tables_functions(small_packing):
    """The cutoff is 2 R_max + skin with R_max rounded up to 0.05 d, so two seeds (largest grains
    0.5996 and 0.5948 d) get the very same jax-md functions, hence the same compiled chunks; and a
    loaded packing keeps the capacities it was saved with (the shapes of the run that made it)
    when they hold it."""
    from granular_jax.dem.files import read_npz
    from granular_jax.dem.neighbors import capacities, grain_cutoff
    from granular_jax.dem.prepare import build_chute

    fns, rmax = [], []
    for seed in (0, 1000):
        chute, pos = build_chute(8, 8, seed)
        rmax.append(float(jnp.max(chute.radius[chute.n_base:])))
        assert grain_cutoff(chute, SKIN) == 2 * 0.6 + SKIN
        fns.append(allocate(pos, chute, SKIN)[1])
    assert rmax[0] != rmax[1] and fns[0] is fns[1]
    sim = load_sim(small_packing[0])[0]
    assert capacities(sim.state.contacts) == tuple(read_npz(small_packing[0])[1]["capacities"])
    # capacities that do not hold the layer are not kept: sized as without them
    c, _ = allocate(pos, chute, SKIN, min_capacity=(1, 1, 1, 1), fit=True)
    ref, _ = allocate(pos, chute, SKIN, min_capacity=(1, 1, 1, 1))
    assert not bool(c.overflow) and capacities(c) == capacities(ref) and capacities(c)[0] > 1


def test_resume_whose_tables_overflow_at_the_checkpoint_shapes_carries_its_springs(small_packing, tmp_path):
    """A checkpoint whose table shapes no longer hold its positions (the uninterrupted run's next
    chunk would overflow there and grow its tables) resumes without error, and the regrown tables
    carry the checkpoint's springs: one chunk later the state is the one resumed from ample
    shapes (the same pairs, springs and forces; shapes differ, so to round-off)."""
    import json

    from granular_jax.dem.driver import advance
    from granular_jax.dem.files import load_checkpoint, save_checkpoint
    from granular_jax.dem.neighbors import capacities
    from granular_jax.protocol import Protocol

    sim, meta, _ = load_sim(small_packing[0], protocol=Protocol.constant(24.0))
    sim = sim.replace(blocks_per_chunk=2)  # short chunks: round-off stays round-off
    assert float(jnp.max(jnp.abs(sim.state.contacts.shear))) > 0  # settled: springs in its contacts
    ample, tight = str(tmp_path / "ample.npz"), str(tmp_path / "tight.npz")
    save_checkpoint(ample, sim, meta)
    with np.load(ample) as z:
        arrays = {k: z[k] for k in z.files}
    m = json.loads(str(arrays["meta"]))
    k, p, c, w = m["capacities"]
    m["capacities"] = [2, p, c, w]  # two neighbours a grain: a dense layer has more
    arrays["meta"] = np.array(json.dumps(m))
    np.savez(tight, **arrays)

    ref, _, _ = load_checkpoint(ample)
    cut, _, _ = load_checkpoint(tight)
    assert ref.regrow_history is None and cut.regrow_history is not None
    assert bool(jnp.any(cut.state.contacts.overflow)) and capacities(cut.state.contacts)[0] == 2
    lost = advance(cut.replace(regrow_history=None), 1)  # regrown from the overflowed tables
    ref, cut = advance(ref, 1), advance(cut, 1)
    assert cut.n_realloc == ref.n_realloc + 1 and cut.regrow_history is None
    assert capacities(cut.state.contacts)[0] > 2
    dev = lambda s: float(jnp.max(jnp.abs(s.state.vel - ref.state.vel)))  # noqa: E731
    print(f"velocity deviation after one chunk: carried {dev(cut):.2e}, lost {dev(lost):.2e}")
    assert dev(cut) < 1e-12 < 1e-6 < dev(lost)

