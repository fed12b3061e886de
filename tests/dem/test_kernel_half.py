"""The half-table force kernel (integrate.grain_forces: each pair once, the partner gathers its
share through the reverse table) against the full-table formulation it replaced (kept here as
the reference), on a settled packing sheared at 24 deg; and the half tables' bookkeeping."""

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from granular_jax.dem.contact import contact_forces
from granular_jax.dem.integrate import _rebuild_state, forces, gravity_vector, motion_ratio, run_blocks, verlet_step
from granular_jax.dem.files import load_sim
from granular_jax.dem.neighbors import allocate, capacities
from granular_jax.dem.driver import advance
from granular_jax.dem.system import wrap_x
from granular_jax.protocol import Protocol

SKIN = 0.3


def reference_forces(pos, vel, omega, c, chute, law, gvec):
    """The full-table kernel before the half table (every pair twice, both springs updated,
    base pairs scatter-added): force (N, 2), torque (N,), new springs (N, K), (P,), sliding."""
    n = chute.n
    rad = chute.radius
    idx_t = c.nbrs.idx.T
    valid = idx_t < n
    dx = wrap_x(pos[:, 0][idx_t] - pos[None, :, 0], chute.lx)
    dz = pos[:, 1][idx_t] - pos[None, :, 1]
    dux = vel[:, 0][idx_t] - vel[None, :, 0]
    duz = vel[:, 1][idx_t] - vel[None, :, 1]
    w_sum = (rad * omega)[None, :] + c.r_j.T * omega[idx_t]
    fx, fz, ft, shear, _, slide = contact_forces(dx, dz, dux, duz, w_sum, c.r_sum.T, c.m_eff.T, c.shear.T, valid, law)
    fxs, fzs, fts = jnp.sum(fx, axis=0), jnp.sum(fz, axis=0), jnp.sum(ft, axis=0)
    bi, bk = c.bi, c.bk
    bvalid = bi < n
    pb = jnp.concatenate([pos, vel, omega[:, None]], axis=1)[bi]
    rk = pos[bk]
    rad_i = rad[bi]
    m_b = 1.0 / jnp.where(bvalid, chute.inv_mass[bi], 1.0)
    bx, bz, bt, bshear, _, bslide = contact_forces(wrap_x(rk[:, 0] - pb[:, 0], chute.lx), rk[:, 1] - pb[:, 1],
                                                   -pb[:, 2], -pb[:, 3], rad_i * pb[:, 4], rad_i + rad[bk], m_b,
                                                   c.bshear, bvalid, law)
    fxs = fxs.at[bi].add(bx, mode="drop")
    fzs = fzs.at[bi].add(bz, mode="drop")
    fts = fts.at[bi].add(bt, mode="drop")
    mob = chute.inv_mass > 0
    mass = jnp.where(mob, jnp.pi / 6.0 * (2.0 * rad) ** 3, 0.0)
    f = jnp.where(mob[:, None], jnp.stack([fxs + mass * gvec[0], fzs + mass * gvec[1]], axis=1), 0.0)
    torque = jnp.where(mob, rad * fts, 0.0)
    return f, torque, shear.T, bshear, (jnp.sum(slide) // 2 + jnp.sum(bslide)).astype(jnp.int32)


@pytest.fixture(scope="module")
def sheared(small_packing):
    """The settled packing after 0.05 s at 24 deg (springs loaded, many sliding contacts: this
    8 d layer flows, then stops after about 0.09 s)."""
    sim = load_sim(small_packing[0], protocol=Protocol.constant(24.0))[0]
    sim = sim.replace(block_steps=50, max_block_steps=50)  # short chunks: stop close to 0.05 s
    return advance(sim, duration_s=0.05)


def _full_layout(c, hshear):
    flat = jnp.concatenate([hshear.reshape(-1), jnp.zeros((1,), hshear.dtype)])
    return flat[c.full_slot]


def test_half_kernel_matches_the_full_table(sheared):
    sim = sheared
    st, ch, law = sim.state, sim.chute, sim.law
    c = st.contacts
    assert st.pos.dtype == jnp.float64
    g = gravity_vector(jnp.deg2rad(24.0), st.pos.dtype)
    # advance the velocities a little so that the springs change in this step
    vel, om = st.vel * 1.01, st.omega * 0.99
    f0, t0, s0, b0, n0 = jax.jit(reference_forces)(st.pos, vel, om, c, ch, law, g)
    f1, t1, s1, b1, n1 = jax.jit(forces)(st.pos, vel, om, c, ch, law, g)
    touching = int(jnp.sum(jnp.abs(c.shear) > 0)) // 2
    assert touching > 30 and int(n0) > 0  # a loaded packing with sliding contacts
    fscale = float(jnp.max(jnp.abs(f0)))
    np.testing.assert_allclose(np.asarray(f1), np.asarray(f0), rtol=0, atol=1e-12 * fscale)
    np.testing.assert_allclose(np.asarray(t1), np.asarray(t0), rtol=0, atol=1e-12 * fscale)
    sscale = float(jnp.max(jnp.abs(s0)))
    np.testing.assert_allclose(np.asarray(_full_layout(c, s1)), np.asarray(s0), rtol=0, atol=1e-12 * sscale)
    np.testing.assert_array_equal(np.asarray(b1), np.asarray(b0))
    assert int(n1) == int(n0)


def test_block_counts_the_sliding_contacts_of_its_last_step(sheared):
    """run_blocks counts contacts at the Coulomb limit only in a block's last step (lax.cond):
    the count equals that of stepping with the count on every step, the dynamics are
    the same to rounding (the two programs fuse the spring update differently: 1 ulp), and the
    count is made afresh (the state came in with -1)."""
    sim = sheared
    st = eqx.tree_at(lambda s: s.n_sliding, sim.state, jnp.asarray(-1, jnp.int32))
    ch, law, prot, tu = sim.chute, sim.law, sim.protocol, sim.units.time
    steps = 7
    a, _, _ = jax.jit(partial(run_blocks, observe=lambda s, c: s.step, n_blocks=1, skin=SKIN),
                      static_argnames="time_unit")(st, ch, law, prot, tu, block_steps=steps)

    def every_step(s):
        s = _rebuild_state(s, ch, SKIN)
        return lax.fori_loop(0, steps, lambda i, q: verlet_step(q, ch, law, prot, tu), s)

    b = jax.jit(every_step)(st)
    assert int(b.n_sliding) > 0
    assert int(a.n_sliding) == int(b.n_sliding)
    for x, y in ((a.pos, b.pos), (a.vel, b.vel), (a.omega, b.omega), (a.contacts.hshear, b.contacts.hshear)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-14 * float(jnp.max(jnp.abs(y))))


def test_half_tables_hold_each_near_pair_once(sheared):
    c, ch = sheared.state.contacts, sheared.chute
    n = ch.n
    h, rev = np.asarray(c.hidx), np.asarray(c.rev)
    w = capacities(c)[3]
    assert h.shape == rev.shape == (w, n) and int(c.half_need) <= w
    owners = np.broadcast_to(np.arange(n), h.shape)
    pairs = [(min(i, j), max(i, j)) for i, j in zip(owners[h < n], h[h < n])]
    assert len(pairs) == len(set(pairs))  # once
    full = {(min(i, j), max(i, j)) for i in range(n) for j in np.asarray(c.nbrs.idx)[i] if j < n}
    assert set(pairs) <= full
    # every pair in the full table within R_i + R_j + skin is in the half table
    p, r = np.asarray(sheared.state.ref_pos if hasattr(sheared.state, "ref_pos") else c.ref_pos), np.asarray(ch.radius)
    near = set()
    for i, j in full:
        d = p[j] - p[i]
        d[0] -= ch.lx * np.round(d[0] / ch.lx)
        if np.hypot(*d) < r[i] + r[j] + SKIN:
            near.add((i, j))
    assert near == set(pairs)
    # balanced ownership: no row of either table holds more than the least possible,
    # ceil(max near pairs of a grain / 2) (the parity rule alone needs more here)
    count = np.bincount(np.array([q for pr in near for q in pr]), minlength=n)
    bound = (int(count.max()) + 1) // 2
    assert int(np.max(np.sum(h < n, axis=0))) <= bound and int(np.max(np.sum(rev < w * n, axis=0))) <= bound
    parity = np.zeros(n, int)
    for i, j in near:
        parity[(i if ((i + j) % 2 == 1) else j)] += 1
    assert max(parity.max(), (count - parity).max()) > bound
    # the reverse table lists, for each partner, exactly the flat slots naming it
    flat_owner = owners.reshape(-1)
    flat_j = h.reshape(-1)
    for j in range(n):
        slots = rev[:, j][rev[:, j] < w * n]
        assert sorted(slots.tolist()) == sorted(np.nonzero(flat_j == j)[0].tolist())
        assert all(flat_owner[s] != j for s in slots)
    # the full layout maps both slots of a pair to its one half slot
    fs = np.asarray(c.full_slot)
    idx = np.asarray(c.nbrs.idx)
    for i in range(n):
        for k in range(idx.shape[1]):
            j = idx[i, k]
            if j < n and (min(i, j), max(i, j)) in near:
                s = fs[i, k]
                assert {flat_owner[s], flat_j[s]} == {i, j}


def test_half_table_holds_every_contact_within_the_motion_bound(small_packing):
    """As tests/dem/test_neighbors.py for the full table: under shear, drift and jitter that
    the staleness bound accepts, every touching pair is in the (per-pair reach) half table."""
    sim = load_sim(small_packing[0])[0]
    chute, pos = sim.chute, sim.state.pos
    c, _ = allocate(pos, chute, SKIN)
    n = chute.n
    h = np.asarray(c.hidx)
    owners = np.broadcast_to(np.arange(n), h.shape)
    table = {(min(i, j), max(i, j)) for i, j in zip(owners[h < n], h[h < n])}
    table |= {(min(i, k), max(i, k)) for i, k in zip(np.asarray(c.bi), np.asarray(c.bk)) if i < n}
    r = np.asarray(chute.radius)
    mob = np.arange(n) >= chute.n_base
    z = np.asarray(pos[:, 1])
    shear = np.stack([0.5 * SKIN * 0.95 * 2 * (z - z[mob].min()) / np.ptp(z[mob]), np.zeros_like(z)], 1)
    jitter = np.random.default_rng(1).normal(0, 0.02, pos.shape)
    checked = 0
    for scale in np.linspace(0.1, 1.6, 16):
        new = pos + jnp.asarray(np.where(mob[:, None], scale * (shear + jitter), 0.0))
        new = new.at[:, 0].set(jnp.mod(new[:, 0], chute.lx))
        if float(motion_ratio(new, pos, chute, SKIN)) > 1.0:
            continue
        p = np.asarray(new)
        d = p[None, :, :] - p[:, None, :]
        d[..., 0] -= chute.lx * np.round(d[..., 0] / chute.lx)
        dist = np.sqrt((d**2).sum(-1))
        i, j = np.nonzero((dist < r[:, None] + r[None, :]) & np.triu(np.ones_like(dist, bool), 1)
                          & (mob[:, None] | mob[None, :]))
        assert set(zip(i.tolist(), j.tolist())) <= table
        checked += 1
    assert checked >= 5


def test_flat_batched_gathers_equal_per_member_gathers():
    """take_rows / take_rows_or_zero under vmap (one flat gather at idx + b M) against the plain
    per-member gathers, out-of-range indices included (clamped / zero), with the indices
    batched or shared and the data batched or shared; take_rows_or_zero on vectors and on rows
    (M, 3), as the kernel gathers the packed pair forces."""
    from granular_jax.dem.integrate import take_rows, take_rows_or_zero

    rng = np.random.default_rng(3)
    b, m = 3, 7
    idx = jnp.asarray(rng.integers(-2, m + 3, size=(b, 4, 5)), jnp.int32)
    for fn, ref, shape in ((take_rows, lambda xs, i: xs[i], (b, m)),
                           (take_rows_or_zero, lambda xs, i: jnp.take(xs, i, axis=0, mode="fill", fill_value=0),
                            (b, m)),
                           (take_rows_or_zero, lambda xs, i: jnp.take(xs, i, axis=0, mode="fill", fill_value=0),
                            (b, m, 3))):
        x = jnp.asarray(rng.normal(size=shape))
        want = np.stack([np.asarray(ref(x[k], idx[k])) for k in range(b)])
        np.testing.assert_array_equal(np.asarray(jax.vmap(fn)(x, idx)), want)
        shared_i = np.stack([np.asarray(ref(x[k], idx[0])) for k in range(b)])
        np.testing.assert_array_equal(np.asarray(jax.vmap(fn, in_axes=(0, None))(x, idx[0])), shared_i)
        shared_x = np.stack([np.asarray(ref(x[0], idx[k])) for k in range(b)])
        np.testing.assert_array_equal(np.asarray(jax.vmap(fn, in_axes=(None, 0))(x[0], idx)), shared_x)
        assert np.all(want[np.asarray(idx) >= m] == 0) if fn is take_rows_or_zero else True
    assert np.any(np.asarray(idx) < 0) and np.any(np.asarray(idx) >= m)


def test_packed_and_field_by_field_partner_gathers_agree(monkeypatch):
    """The two ways grain_forces gathers the partner's share (packed (W, N, 3) rows for small
    systems, field by field above ``PACKED_GATHER_MAX_N``) give the same per-grain sums to
    round-off (the same terms summed in the same order), on a settled packing."""
    import jax.numpy as jnp

    import os

    from granular_jax.dem import integrate as ig
    from granular_jax.dem.files import load_sim

    sim = load_sim(os.path.join(os.path.dirname(__file__), "..", "data", "packing_h10_lx40_rest.npz"))[0]
    st = sim.state  # a settled packing: every grain in contact
    args = (st.pos, st.vel, st.omega, st.contacts, sim.chute, sim.law)
    assert sim.chute.n <= ig.PACKED_GATHER_MAX_N
    packed = ig.grain_forces(*args)
    monkeypatch.setattr(ig, "PACKED_GATHER_MAX_N", 0)
    fields = ig.grain_forces(*args)
    assert float(jnp.max(jnp.abs(packed[0]))) > 0
    for a, b in zip(packed[:3], fields[:3]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(a))))
