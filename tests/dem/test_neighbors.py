"""The staleness bound of the neighbour tables (integrate.motion_ratio): whenever it says the
tables are fresh (ratio <= 1), every pair in contact at the displaced positions is in the
tables built at the reference positions; and it catches motions that break them."""

import jax.numpy as jnp
import numpy as np

from granular_jax.dem.integrate import motion_ratio
from granular_jax.dem.io import load_sim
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


def _layer(path):
    sim = load_sim(path)[0]  # a settled packing (dense: many contacts)
    return sim.chute, sim.state.pos


def test_fresh_tables_hold_every_contact_under_shear_and_drift(small_packing):
    """Shear (displacement growing with height, up to 0.5 d: twice the usual skin/2 bound's
    allowance at the top), a common drift, and random jitter: the bound stays <= 1 and no
    contact is missed; scaled until the bound exceeds 1, it reports stale."""
    chute, pos = _layer(small_packing[0])
    c, _ = allocate(pos, chute, SKIN)
    assert len(_touching(pos, chute)) > 50
    rng = np.random.default_rng(0)
    mob = np.arange(chute.n) >= chute.n_base
    z = np.asarray(pos[:, 1])
    base = np.stack([0.5 * SKIN * 0.95 * 2 * (z - z[mob].min()) / np.ptp(z[mob]), np.zeros_like(z)], 1)
    jitter = rng.normal(0, 0.02, pos.shape)
    checked = 0
    for scale in np.linspace(0.1, 1.6, 16):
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
