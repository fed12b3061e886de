"""Batches: several packings as one vmapped :class:`~granular_jax.dem.sim.Sim`, and back.

:func:`batch_sims` (packings of one thickness -> a batch, histories carried by pair),
:func:`member` (one member as a single system), :func:`ensemble_steady` (steady runs of a
batch at one angle, with the mean and spread of u_top over members).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..protocol import Protocol
from .neighbors import History, capacities
from .sim import Sim, new_sim
from .steady import steady_measure


def stack_members(items):
    """Stack a list of pytrees along a new leading axis (packings -> a vmapped batch)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *items)


def _history(sim: Sim, k: int, p: int) -> History:
    """A single sim's contact history padded to k grain slots and p base slots."""
    n, c = sim.chute.n, sim.state.contacts

    def pad(a, width, fill):
        a = jnp.asarray(a)
        extra = width - a.shape[-1]
        return a if extra == 0 else jnp.concatenate([a, jnp.full(a.shape[:-1] + (extra,), fill, a.dtype)], axis=-1)

    return History(pad(c.nbrs.idx, k, n), pad(c.shear, k, 0), pad(c.bi, p, n), pad(c.bk, p, n), pad(c.bshear, p, 0))


def batch_sims(sims, protocols=None) -> Sim:
    """Several single-system Sims with the same grain count, base and L_x (packings of one
    thickness and different seeds: the count depends on h and L_x only) as one vmapped
    batch, starting at step 0.

    The box height becomes the largest member's (a static field), the tables are
    reallocated for the batch at the widest member's capacities, each member's contact
    history is carried over by pair, and the batch runs with the shortest member's blocks.
    ``protocols``: one per member, or one Protocol for all (default: each member's own).
    Its members are spread over the devices as :func:`new_sim` says.
    """
    sims = list(sims)
    key = {(s.chute.n, s.chute.n_base, s.chute.lx) for s in sims}
    if len(key) != 1 or any(s.batched for s in sims):
        raise ValueError("batch_sims: members must be single systems with the same grain count, base and L_x, "
                         f"got (n, n_base, lx) = {sorted(key)}")
    if protocols is None:
        protocols = [s.protocol for s in sims]
    elif isinstance(protocols, Protocol):
        protocols = [protocols] * len(sims)
    if len(protocols) != len(sims):
        raise ValueError(f"batch_sims: need one protocol per member ({len(sims)}), got {len(protocols)}")
    lz = max(s.chute.lz for s in sims)
    caps = [capacities(s.state.contacts) for s in sims]
    k, p = max(c[0] for c in caps), max(c[1] for c in caps)
    st = [s.state for s in sims]
    arrays = (stack_members([x.pos for x in st]), stack_members([x.vel for x in st]),
              stack_members([x.omega for x in st]), stack_members([dataclasses.replace(s.chute, lz=lz) for s in sims]),
              stack_members([s.law for s in sims]), stack_members(protocols),
              stack_members([_history(s, k, p) for s in sims]))
    pos, vel, omega, chute, law, prot, hist = arrays
    s0 = sims[0]
    if any(s.open_end != s0.open_end for s in sims):
        raise ValueError("batch_sims: members must share the open chute's layout (or all be periodic)")
    out = new_sim(pos, vel, omega, chute, law, prot, s0.units, skin=s0.skin,
                  block_steps=min(s.block_steps for s in sims), blocks_per_chunk=s0.blocks_per_chunk,
                  schedule=s0.schedule, history=hist, max_block_steps=s0.max_block_steps,
                  min_capacity=(k, p, max(c[2] for c in caps), max(c[3] for c in caps)))
    return out.replace(open_end=s0.open_end)


def member(sim: Sim, i: int) -> Sim:
    """Member ``i`` of a batched sim as a single sim (same tables, history kept; new series)."""
    take = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731
    return dataclasses.replace(sim, state=take(sim.state), chute=take(sim.chute), law=take(sim.law),
                               protocol=take(sim.protocol), batched=False, series={}, profile_sums=None, chunk=0,
                               n_realloc=0)


def _mean_std(x):
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    m = float(np.mean(x[ok])) if ok.any() else float("nan")
    sd = float(np.std(x[ok], ddof=1)) if ok.sum() > 1 else float("nan")
    return m, sd


def ensemble_steady(sims, theta_deg: float, duration_s: float, *, transient_fraction=0.5, on_chunk=None) -> dict:
    """Steady runs of several packings at one angle as one vmapped batch
    (:func:`batch_sims`, :func:`steady_measure`): per-member statistics over the window (the
    last 1 - transient_fraction of the run), the mean and sample standard deviation of
    u_top over members (``mean_m_s``, ``std_m_s``) [m/s], the ensemble profiles, ``sim``."""
    batch = sims if isinstance(sims, Sim) else batch_sims(sims)
    if not batch.batched:
        raise ValueError("ensemble_steady: needs a batch (a list of Sims or a batched Sim)")
    n = np.asarray(batch.state.step).shape[0]
    batch = batch.replace(protocol=stack_members([Protocol.constant(theta_deg)] * n))
    batch, r = steady_measure(batch, duration_s, transient_fraction=transient_fraction, on_chunk=on_chunk)
    m, sd = _mean_std(r["u_top_m_s"])
    return dict(r, mean_m_s=m, std_m_s=sd, sim=batch)
