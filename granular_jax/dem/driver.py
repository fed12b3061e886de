"""The driver: advance a :class:`~granular_jax.dem.sim.Sim` chunk by chunk.

A chunk = ``blocks_per_chunk`` blocks of ``block_steps`` steps, one jitted call. After each
chunk the driver checks, outside jit:
- overflow of any neighbour table -> reallocate with 1.25x capacity from the state at the
  chunk start, carrying history by pair, and redo the chunk;
- stale tables (motion since the rebuild beyond what the skin covers, see
  :func:`granular_jax.dem.integrate.motion_ratio`) -> halve block_steps, redo; after a good
  chunk the next one's blocks are sized for a motion ratio of ``BLOCK_TARGET``
  (:func:`next_block_steps`: the motion grows about linearly with the steps; at most twice
  as long, up to ``max_block_steps``), so a flow that slows down rebuilds less often again;
- NaN/inf or grains leaving the domain -> :class:`~granular_jax.dem.errors.BlowUpError`
  naming the likely cause; the state of the last good chunk is kept (``sim`` is not
  advanced) for the checkpoint.
"""

from __future__ import annotations

import math
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..protocol import Protocol
from .errors import BlowUpError
from .integrate import run_blocks_batch, run_blocks_jit
from .measure import observe
from .neighbors import allocate, capacities, grown_capacities
from .sim import Sim, first_step, steps_for

BLOCK_TARGET = 0.75  # the motion ratio the next chunk's blocks are sized for (1: stale)

def next_block_steps(steps: int, motion: float, cap: int) -> int:
    """Block length for the next chunk after a good one of ``steps``-step blocks whose largest
    motion ratio was ``motion``: ``steps * BLOCK_TARGET / motion`` (the motion grows about
    linearly with the steps), changed only when that is 1.25x longer (at most 2x, up to
    ``cap``) or 1.2x shorter (motion > 0.9: at most halved), so block lengths stay put in a
    steady flow."""
    want = steps * BLOCK_TARGET / motion if motion > 0 else math.inf
    if want >= 1.25 * steps and steps < cap:
        return int(min(cap, 2 * steps, want))
    if motion > 0.9:
        return max(1, int(max(steps // 2, want)))
    return steps

def _blowup_message(sim: Sim, flags) -> str:
    t = sim.time_s
    dt_ratio = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    if np.any(flags["nonfinite"]):
        return (f"DEM blew up at t = {t:.4g} s (NaN/inf in positions or velocities): the time step "
                f"({dt_ratio:.3g} s) is probably too large for the contact stiffness, or grains were "
                f"placed overlapping; the last good state is kept")
    return (f"DEM blew up at t = {t:.4g} s: grains left the domain (below z = 0 or above "
            f"lz - 3 = {sim.chute.lz - 3:g} d): a hole in the base or a violent collision (time step too "
            f"large for the stiffness?); the last good state is kept")


def advance(sim: Sim, n_chunks: int | None = None, *, duration_s: float | None = None,
            on_chunk: Callable | None = None, stop_when: Callable | None = None,
            after_chunk: Callable | None = None) -> Sim:
    """The Sim after ``n_chunks`` chunks, or (``duration_s``) after chunks until the simulated
    time has grown by at least duration_s: a chunk redone with shorter blocks is shorter, so
    a stage given as a time is run by time, never by a chunk count. ``after_chunk(sim) ->
    sim`` after each good chunk, before anything else sees it (a driver's own bookkeeping:
    series it records, a protocol it changes); then ``on_chunk(sim, series_chunk)``
    (checkpoints, progress) and ``stop_when(sim) -> bool``, which ends the loop early. A
    :class:`~granular_jax.dem.errors.BlowUpError` carries the last good Sim as ``.sim``."""
    if (n_chunks is None) == (duration_s is None):
        raise TypeError("advance: give exactly one of n_chunks and duration_s")
    tu = sim.units.time
    target = None if duration_s is None else first_step(sim) + steps_for(sim, duration_s)
    done_chunks = 0
    while (target is None and done_chunks < int(n_chunks)) or (target is not None and first_step(sim) < target):
        done_chunks += 1
        while True:
            kw = dict(observe=observe if sim.open_end is None else sim.open_end.observer(),
                      n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps,
                      skin=sim.skin, schedule=sim.schedule)
            fn = run_blocks_batch if sim.batched else run_blocks_jit
            new, ser, flags = fn(sim.state, sim.chute, sim.law, sim.protocol, tu, **kw)
            flags = jax.device_get(flags)
            if np.any(flags["overflow"]):  # checked first: an overflowed chunk is not physics
                grow = grown_capacities(new.contacts)
                if grow == capacities(sim.state.contacts):  # flagged but no bit set: grow all
                    k, p, c, w = grow
                    grow = (int(math.ceil(1.25 * k)) + 1, int(math.ceil(1.25 * p)) + 2, int(math.ceil(1.25 * c)) + 1,
                            w + 1)
                old = sim.state.contacts if sim.regrow_history is None else sim.regrow_history
                contacts, _ = allocate(sim.state.pos, sim.chute, sim.skin, old=old, min_capacity=grow)
                sim = sim.replace(state=eqx.tree_at(lambda s: s.contacts, sim.state, contacts),
                                  n_realloc=sim.n_realloc + 1)
                continue
            if np.any(flags["stale"]):
                if sim.block_steps <= 1:
                    raise BlowUpError("grains move more than skin/2 in one step: blow-up or skin too small", sim)
                sim = sim.replace(block_steps=max(1, sim.block_steps // 2), n_stale=sim.n_stale + 1)
                continue
            if np.any(flags["nonfinite"]) or np.any(flags["escaped"]):
                raise BlowUpError(_blowup_message(sim, flags), sim)
            break
        good = sim
        sim = sim.replace(state=new, chunk=sim.chunk + 1, regrow_history=None)
        if sim.open_end is not None:  # the grains past the open end leave the dynamics
            sim = sim.open_end.remove_outflow(sim, last_good=good)
        ser = jax.device_get(ser)
        series = dict(sim.series)
        for key, val in ser.items():
            val = np.asarray(val)
            if sim.batched:
                val = np.swapaxes(val, 0, 1)  # (blocks, batch)
            series[key] = tuple(series.get(key, ())) + (val,)
        sim = sim.replace(block_steps=next_block_steps(sim.block_steps, float(np.max(flags["motion"])),
                                                       sim.max_block_steps), series=series)
        if after_chunk is not None:
            sim = after_chunk(sim)
        if on_chunk is not None:
            on_chunk(sim, ser)
        if stop_when is not None and stop_when(sim):
            break
    return sim


def restart(sim: Sim, protocol: Protocol) -> Sim:
    """A new stage of ``sim``: ``protocol``, t = 0 (the step counter), empty series."""
    state = eqx.tree_at(lambda s: s.step, sim.state, jnp.zeros_like(sim.state.step))
    return sim.replace(protocol=protocol, state=state, series={}, chunk=0)
