"""Spatial order of the grains: the mobile grains renumbered row by row, so that grains near in
space are near in memory.

The force kernel gathers each pair partner's position, velocity and spin by index
(:func:`granular_jax.dem.integrate.grain_forces`). In row order a grain's partners lie within
about two rows' worth of indices of it, so these gathers stay in cache. In a random order they
miss once the gathered fields outgrow it, which is what a pour leaves behind in a wide box
(``benchmarks/bench_dem.py --order``).

Rows are ``row`` [d] high in z (one mean diameter); within a row the grains go by x. The base
grains (the first ``n_base``) keep their places. A renumbered Sim is the same physical state:
the same positions, velocities, spins and contact history (every spring carried by its pair),
and the same stored forces: its run goes on as the original's would, but for the order of the
force sums (round-off).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .neighbors import History
from .sim import Sim, new_sim


def row_order(pos, n_base: int, row: float = 1.0) -> np.ndarray:
    """Permutation (N,) int: base grains first, unchanged, then the mobile grains by
    (floor(z / row), x). ``pos`` (N, 2) [d]. ``perm[new] = old``."""
    p = np.asarray(pos, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"row_order: pos must have shape (N, 2), got {p.shape}")
    if not 0 <= n_base <= p.shape[0]:
        raise ValueError(f"row_order: n_base must be in [0, {p.shape[0]}], got {n_base}")
    if not row > 0:
        raise ValueError(f"row_order: row must be > 0 [d], got {row}")
    mob = p[n_base:]
    keys = np.lexsort((mob[:, 0], np.floor(mob[:, 1] / row)))  # last key is the primary one
    return np.concatenate([np.arange(n_base), n_base + keys]).astype(np.int64)


def locality(idx, n: int) -> float:
    """Mean |i - j| over the real slots of a full table ``idx`` (N, K) (pad n), over n: about
    the row width over n in row order, about 1/3 in a random one."""
    idx = np.asarray(idx)
    i = np.broadcast_to(np.arange(idx.shape[0])[:, None], idx.shape)
    real = idx < n
    return float(np.mean(np.abs(idx[real] - i[real]))) / n


def _check_perm(perm, n: int, n_base: int) -> np.ndarray:
    perm = np.asarray(perm, dtype=np.int64)
    if perm.shape != (n,) or not np.array_equal(np.sort(perm), np.arange(n)):
        raise ValueError(f"renumber: perm must be a permutation of range({n}) (one per member of a batch)")
    if not np.array_equal(perm[:n_base], np.arange(n_base)):
        raise ValueError("renumber: perm must keep the base grains (the first n_base) in place")
    return perm


def _renamed_history(perm, idx, shear, bi, bk, bshear):
    """One chute's history (numpy) under the new names: row k is old row perm[k], and every
    partner index j becomes its new name (the pad value n stays n)."""
    n = perm.size
    inv = np.empty(n + 1, dtype=np.int64)
    inv[perm] = np.arange(n)
    inv[n] = n
    return (inv[idx[perm]].astype(idx.dtype), shear[perm], inv[bi].astype(bi.dtype), bk, bshear)


def renumber(sim: Sim, perm) -> Sim:
    """``sim`` with grain ``perm[k]`` renamed k (a permutation that keeps the base grains in
    place; for a batch, (B, N): one per member): the state, the chute's per-grain arrays and the
    contact history follow their grains. The tables are allocated again, sized to the new
    numbering. The stored forces (those of the last step, at its half-step velocities) and the
    step counter are kept, so the run goes on as it would have. Series and bookkeeping are kept."""
    c, st, ct = sim.chute, sim.state, sim.state.contacts
    n = c.n
    if sim.batched:
        b = st.pos.shape[0]
        perm = np.asarray(perm)
        if perm.shape != (b, n):
            raise ValueError(f"renumber: a batch of {b} needs perm of shape ({b}, {n}), got {perm.shape}")
        perm = np.stack([_check_perm(p, n, c.n_base) for p in perm])
        steps = np.asarray(st.step)
        if not np.all(steps == steps.flat[0]):
            raise ValueError("renumber: the members of a batch must be at the same step")
        step = int(steps.flat[0])
        parts = [_renamed_history(perm[m], *(np.asarray(x[m]) for x in (ct.nbrs.idx, ct.shear, ct.bi, ct.bk,
                                                                            ct.bshear))) for m in range(b)]
        hist = History(*(jnp.asarray(np.stack([p[k] for p in parts])) for k in range(5)))
        pj = jnp.asarray(perm)

        def take(a):  # (B, N, ...) member-wise by perm
            return jnp.take_along_axis(a, pj.reshape(pj.shape + (1,) * (a.ndim - 2)), axis=1)
    else:
        perm = _check_perm(perm, n, c.n_base)
        step = st.step
        hist = History(*(jnp.asarray(x) for x in _renamed_history(
            perm, *(np.asarray(x) for x in (ct.nbrs.idx, ct.shear, ct.bi, ct.bk, ct.bshear)))))
        pj = jnp.asarray(perm)

        def take(a):
            return a[pj]
    hist = eqx.tree_at(lambda h: (h.shear, h.bshear), hist, (hist.shear.astype(st.pos.dtype),
                                                             hist.bshear.astype(st.pos.dtype)))
    chute = eqx.tree_at(lambda ch: (ch.radius, ch.inv_mass, ch.inv_inertia), c,
                        (take(c.radius), take(c.inv_mass), take(c.inv_inertia)))
    fresh = new_sim(take(st.pos), take(st.vel), take(st.omega), chute, sim.law, sim.protocol, sim.units,
                    skin=sim.skin, block_steps=sim.block_steps, blocks_per_chunk=sim.blocks_per_chunk,
                    schedule=sim.schedule, history=hist, step=step, max_block_steps=sim.max_block_steps,
                    force=take(st.force), torque=take(st.torque), n_sliding=st.n_sliding)
    return sim.replace(state=fresh.state, chute=fresh.chute, n_realloc=sim.n_realloc + fresh.n_realloc)


def spatial_order(sim: Sim, row: float = 1.0) -> Sim:
    """``sim`` renumbered in row order (:func:`row_order`, :func:`renumber`; each member of a
    batch by its own positions)."""
    if sim.batched:
        pos = np.asarray(sim.state.pos)
        return renumber(sim, np.stack([row_order(p, sim.chute.n_base, row) for p in pos]))
    return renumber(sim, row_order(sim.state.pos, sim.chute.n_base, row))


__all__ = ["row_order", "locality", "renumber", "spatial_order"]
