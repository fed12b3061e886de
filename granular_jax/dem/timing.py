"""Synthetic flowing layers and the timers the DEM benchmarks and the GPU check share.

:func:`lattice`: a jittered lattice of about h x L_x grains over the rough base, moving with
the 24 deg Bagnold profile u(z) = u_top (1 - (1 - zeta)^(3/2)), zeta the height above the base
over the layer's; :func:`single_sim` / :func:`batch_sim` make Sims of it (one chute, or a
vmapped batch of seeds). :func:`timed`: particle-steps per second of a Sim after a warm-up;
:func:`loop_time`: seconds per iteration of a jitted ``fori_loop``.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..params import Contact, Material
from ..protocol import Protocol
from .batch import stack_members
from .driver import advance
from .neighbors import capacities
from .prepare import build_chute
from .sim import first_step, new_sim
from .system import Law, Units


def lattice(h, lx, seed, dtype, u_top=0.76):
    """(chute, pos, vel): a jittered lattice of about h x lx grains over the rough base moving
    with the 24 deg Bagnold profile of surface velocity u_top [m/s]."""


    units = Units.of(Material())
    chute, _ = build_chute(h, lx, seed, dtype=dtype)
    rng = np.random.default_rng(seed)
    n = chute.n_mobile
    per_row = int(lx // 1.22)
    i = np.arange(n)
    x = ((i % per_row) + 0.5 * ((i // per_row) % 2) + 0.5) * lx / per_row + rng.uniform(-0.05, 0.05, n)
    z = 3.6 + (i // per_row) * 1.06
    base = np.asarray(jax.device_get(chute.radius[: chute.n_base]))
    xb = (np.arange(chute.n_base) + 0.5) * lx / chute.n_base
    pos = np.concatenate([np.stack([xb, base], 1), np.stack([np.mod(x, lx), z], 1)])
    lz = float(np.ceil(z.max() + 12))
    chute = dataclasses.replace(chute, lz=lz)
    zeta = np.clip((pos[:, 1] - 1.5) / (z.max() - 1.5), 0.0, 1.0)
    u = u_top / units.velocity * (1.0 - (1.0 - zeta) ** 1.5)
    vel = np.where(np.arange(len(pos))[:, None] >= chute.n_base, np.stack([u, np.zeros_like(u)], 1), 0.0)
    return chute, jnp.asarray(pos, dtype), jnp.asarray(vel, dtype)


def make_case(h, lx, seed, dtype, stiffness_scale=100.0, u_top=0.76):

    law = Law.from_si(Contact(), Material(), 0.1, stiffness_scale).astype(dtype)
    chute, pos, vel = lattice(h, lx, seed, dtype, u_top)
    return chute, pos, vel, law


def single_sim(h, lx, dtype, *, schedule="fixed", skin=0.3, stiffness_scale=100.0, u_top=0.76):
    """(sim, mobile grains) of one chute of about h x lx grains."""


    chute, pos, vel, law = make_case(h, lx, 0, dtype, stiffness_scale, u_top)
    sim = new_sim(pos, vel, jnp.zeros(chute.n, dtype), chute, law, Protocol.constant(24.0), Units.of(Material()),
                  schedule=schedule, skin=skin)
    return sim, chute.n_mobile


def batch_sim(b, h, lx, dtype, *, schedule="fixed", skin=0.3, stiffness_scale=100.0, u_top=0.76):
    """(sim, mobile grains in all) of a vmapped batch of b chutes (seeds 0..b-1)."""


    items = [make_case(h, lx, s, dtype, stiffness_scale, u_top) for s in range(b)]
    chute = stack_members([it[0] for it in items])
    pos = stack_members([it[1] for it in items])
    vel = stack_members([it[2] for it in items])
    law = stack_members([it[3] for it in items])
    prot = stack_members([Protocol.constant(24.0)] * b)
    sim = new_sim(pos, vel, jnp.zeros(pos.shape[:2], dtype), chute, law, prot, Units.of(Material()),
                  schedule=schedule, skin=skin)
    return sim, b * items[0][0].n_mobile


def timed(sim, n_mobile, label, *, steps=2000, warmup=30000, out=print):
    """Particle-steps/s of ``sim`` after a warm-up (compile, compaction, reallocations)."""

    sim = advance(sim, max(1, warmup // sim.steps_per_chunk))  # compile + compaction + reallocations
    sim = advance(sim, 1)  # compile of the final shapes
    jax.block_until_ready(sim.state.pos)
    for _attempt in range(4):  # a window with a reallocation times a recompile: redo it
        before, stale_before, s0 = sim.n_realloc, sim.n_stale, first_step(sim)
        t0 = time.perf_counter()
        sim = advance(sim, max(1, steps // sim.steps_per_chunk))
        jax.block_until_ready(sim.state.pos)
        wall = time.perf_counter() - t0
        if sim.n_realloc == before:
            break
    rate = n_mobile * (first_step(sim) - s0) / wall  # steps counted: blocks may have changed length
    out(f"particle_steps_per_s_{label}: {rate:.4g}")
    print(f"#   {label}: (K, P, cell, W)={capacities(sim.state.contacts)} block_steps={sim.block_steps} "
          f"reallocs={sim.n_realloc} stale_redos_in_window={sim.n_stale - stale_before} wall={wall:.2f}s",
          file=sys.stderr, flush=True)
    return rate


def loop_time(fn, carry, reps):
    """Seconds per iteration of ``carry = fn(carry)`` in a jitted fori_loop (after compile)."""

    run = jax.jit(lambda c, n: lax.fori_loop(0, n, lambda i, x: fn(x), c))
    jax.block_until_ready(run(carry, 2))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(run(carry, reps))
        best = min(best, time.perf_counter() - t0)
    return best / reps


def lammps_run(sim, protocol, duration, np_=1, **kw):
    """LAMMPS on ``sim``'s packing and protocol for ``duration`` [s] (``np_`` MPI processes), in a
    fresh temporary directory: (directory, wall s, the log's loop times [s])."""
    import os
    import re
    import tempfile

    from . import lammps as L

    d = tempfile.mkdtemp(prefix="bench_lammps_")
    L.export(sim, d, protocol, duration, profile_snapshots=0, **kw)
    t0 = time.perf_counter()
    L.run(d, np_, progress=False)
    wall = time.perf_counter() - t0
    with open(os.path.join(d, "log.lammps")) as f:
        loops = [float(m.group(1)) for m in re.finditer(r"Loop time of ([0-9.eE+-]+)", f.read())]
    return d, wall, loops
