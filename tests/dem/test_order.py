"""Spatial order (granular_jax.dem.order): a renumbered chute is the same physical state, and row
order puts pair partners near each other in memory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granular_jax.dem.driver import advance, restart
from granular_jax.dem.files import load_sim
from granular_jax.dem.integrate import initial_state
from granular_jax.dem.order import locality, renumber, row_order, spatial_order
from granular_jax.protocol import Protocol


def _shuffle(n, n_base, seed=3):
    rng = np.random.default_rng(seed)
    return np.concatenate([np.arange(n_base), n_base + rng.permutation(n - n_base)])


def _springs(sim):
    """{(i, j): tangential spring} of every real slot of the full table, and {(i, k): spring} of the base pairs."""
    c = sim.state.contacts
    idx, sh = np.asarray(c.nbrs.idx), np.asarray(c.shear)
    n = sim.chute.n
    grain = {(i, int(j)): float(sh[i, s]) for i in range(n) for s, j in enumerate(idx[i]) if j < n}
    base = {(int(i), int(k)): float(s) for i, k, s in zip(np.asarray(c.bi), np.asarray(c.bk), np.asarray(c.bshear))
            if i < n}
    return grain, base


def _same_springs(g0, b0, g1, b1, inv):
    """The springs of the old tables under the new names are those of the new tables. The new
    tables are built at the current positions, so they may hold pairs that came near since the
    last rebuild, and lose pairs that moved apart: springs of 0 either way."""
    for old, new in ((g0, g1), (b0, b1)):
        renamed = {(int(inv[i]), int(inv[j]) if old is g0 else j): v for (i, j), v in old.items()}
        for key in renamed.keys() & new.keys():
            assert new[key] == renamed[key]
        assert all(renamed[key] == 0.0 for key in renamed.keys() - new.keys())
        assert all(new[key] == 0.0 for key in new.keys() - renamed.keys())
        assert sum(v != 0.0 for v in new.values()) == sum(v != 0.0 for v in renamed.values())


@pytest.fixture(scope="module")
def flowing(small_packing):
    """The shared packing after two chunks of flow at 24 deg: moving grains, loaded springs."""
    sim, _, _ = load_sim(small_packing[0], dtype=jnp.float64)
    return advance(restart(sim, Protocol.constant(24.0)), 2)


def test_renumbered_chute_is_the_same_state(flowing):
    sim = flowing
    n = sim.chute.n
    perm = _shuffle(n, sim.chute.n_base)
    new = renumber(sim, perm)
    st, ns = sim.state, new.state
    np.testing.assert_array_equal(np.asarray(ns.pos), np.asarray(st.pos)[perm])
    np.testing.assert_array_equal(np.asarray(new.chute.radius), np.asarray(sim.chute.radius)[perm])
    # every spring follows its pair: the same springs under the new names
    g0, b0 = _springs(sim)
    g1, b1 = _springs(new)
    inv = np.argsort(perm)
    assert sum(abs(v) > 0 for v in g0.values()) > 20  # the test sees loaded springs
    _same_springs(g0, b0, g1, b1, inv)
    # forces evaluated again from the new tables, at the same positions, velocities and springs:
    # equal to those from the old tables but for the order of the sums
    def evaluated(x):
        return initial_state(x.state.pos, x.state.vel, x.state.omega, x.state.contacts, x.chute, x.law,
                             x.protocol, x.units.time, x.state.step)
    e0, e1 = evaluated(sim), evaluated(new)
    f0 = np.asarray(e0.force)[perm]
    assert np.abs(f0).max() > 0.1
    np.testing.assert_allclose(np.asarray(e1.force), f0, rtol=0, atol=1e-12 * np.abs(f0).max())
    t0 = np.asarray(e0.torque)[perm]
    np.testing.assert_allclose(np.asarray(e1.torque), t0, rtol=0, atol=1e-12 * np.abs(t0).max())
    assert int(e1.n_sliding) == int(e0.n_sliding)
    np.testing.assert_array_equal(np.asarray(ns.force), np.asarray(st.force)[perm])  # the stored ones, kept
    assert int(ns.n_sliding) == int(st.n_sliding)
    assert int(ns.step) == int(st.step)


def test_renumbered_chute_follows_the_same_trajectory(flowing):
    """100 steps on from the same state under two numberings (two blocks, a table rebuild
    between them): the grains stay together to round-off (float64: the sums' order is all that
    differs; over whole chunks the flow's chaos amplifies it to grain-size differences)."""
    sim = flowing.replace(block_steps=50, blocks_per_chunk=2)
    perm = _shuffle(sim.chute.n, sim.chute.n_base, seed=5)
    a = advance(sim, 1)
    b = advance(renumber(sim, perm), 1)
    assert int(b.state.step) == int(a.state.step) == int(sim.state.step) + 100
    moved = np.abs(np.asarray(a.state.pos) - np.asarray(sim.state.pos)).max()
    assert moved > 1e-3  # the grains did move
    dp = np.abs(np.asarray(b.state.pos) - np.asarray(a.state.pos)[perm])
    assert dp.max() < 1e-12
    v = np.abs(np.asarray(a.state.vel)).max()
    assert np.abs(np.asarray(b.state.vel) - np.asarray(a.state.vel)[perm]).max() < 1e-10 * v


def test_row_order_brings_partners_near_in_memory():
    """A 1000-grain layer numbered at random: partners are about n/3 apart; in row order, about a
    row (L_x / mean diameter grains) apart."""
    from granular_jax.dem.sim import new_sim
    from granular_jax.dem.system import Units
    from granular_jax.dem.timing import make_case
    from granular_jax.params import Material
    chute, pos, vel, law = make_case(10, 100, 0, jnp.float64)
    sim = new_sim(pos, vel, jnp.zeros(chute.n, jnp.float64), chute, law, Protocol.constant(24.0),
                  Units.of(Material()))
    n = chute.n
    shuffled = renumber(sim, _shuffle(n, chute.n_base))
    loc_random = locality(shuffled.state.contacts.nbrs.idx, n)
    ordered = spatial_order(shuffled)
    loc_rows = locality(ordered.state.contacts.nbrs.idx, n)
    assert 0.25 < loc_random < 0.4
    per_row = 100 / 1.06  # grains in a row of 1 d (lattice spacing about 1.06 d)
    assert loc_rows < 2.0 * per_row / n
    # a row order is idempotent
    np.testing.assert_array_equal(row_order(ordered.state.pos, chute.n_base), np.arange(n))
    f0 = jax.device_get(shuffled.state.force)
    np.testing.assert_array_equal(np.sort(np.asarray(ordered.state.force)[:, 1]), np.sort(np.asarray(f0)[:, 1]))


def test_renumber_refuses_what_is_not_a_renumbering(flowing):
    n, nb = flowing.chute.n, flowing.chute.n_base
    with pytest.raises(ValueError, match="perm must be a permutation"):
        renumber(flowing, np.zeros(n, int))
    moved = np.arange(n)
    moved[[0, nb]] = moved[[nb, 0]]
    with pytest.raises(ValueError, match="keep the base grains"):
        renumber(flowing, moved)
    with pytest.raises(ValueError, match="row must be > 0"):
        row_order(flowing.state.pos, nb, row=0.0)


def test_renumbered_batch_runs_each_member_as_before(packing_pair):
    """A batch of two packings, each member renumbered by its own permutation: each member's
    grains, springs and stored forces follow, and 100 steps on (a rebuild between two blocks) the
    batch agrees with the one not renumbered to round-off."""
    from granular_jax.dem.batch import batch_sims, member
    sims = [load_sim(p, dtype=jnp.float64)[0] for p in packing_pair]
    batch = advance(batch_sims(sims, Protocol.constant(24.0)), 1).replace(block_steps=50, blocks_per_chunk=2)
    n, nb = batch.chute.n_base + sims[0].chute.n_mobile, batch.chute.n_base
    perms = np.stack([_shuffle(n, nb, seed=7), _shuffle(n, nb, seed=8)])
    new = renumber(batch, perms)
    for m in range(2):
        a, b = member(batch, m), member(new, m)
        np.testing.assert_array_equal(np.asarray(b.state.pos), np.asarray(a.state.pos)[perms[m]])
        np.testing.assert_array_equal(np.asarray(b.state.force), np.asarray(a.state.force)[perms[m]])
        inv = np.argsort(perms[m])
        _same_springs(*_springs(a), *_springs(b), inv)
    a, b = advance(batch, 1), advance(new, 1)
    for m in range(2):
        dp = np.abs(np.asarray(b.state.pos[m]) - np.asarray(a.state.pos[m])[perms[m]])
        assert dp.max() < 1e-12
    np.testing.assert_array_equal(np.asarray(b.state.step), np.asarray(a.state.step))
    with pytest.raises(ValueError, match="needs perm of shape"):
        renumber(batch, perms[0])
