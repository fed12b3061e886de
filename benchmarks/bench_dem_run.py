"""DEM end to end: what a user's run costs beyond the kernel (issue 10, section 1).

    python benchmarks/bench_dem_run.py [--h 20] [--lx 20] [--float64] [--chunks 40] [--cli-s 0.3]

One chute (about h x lx grains, poured, then flowing at 24 deg from rest, stiffness / 100,
float32 unless --float64), timed after compilation, all in particle-steps per CPU
second of the process (mobile grains x steps / CPU time: on a machine whose cores are shared
the CPU time is what a layer costs, the wall time also counts the others' load; run it
pinned to one core with one XLA thread so that CPU and wall agree when the core is free;
``wall_*`` lines give the wall rates) and the overhead of each layer against the kernel:

- ``kernel``: the jitted chunk (``run_blocks_jit``) called back to back, nothing else, timed
  before each phase at that phase's state, block length and tables (``kernel_at_<phase>``):
  each overhead is the phase against its own kernel;
- ``advance``: :func:`granular_jax.dem.driver.advance` (flags, series, Python per chunk);
- ``steady``: :func:`~granular_jax.dem.steady.steady_measure` (profile snapshots per chunk);
- ``ramp``: :func:`~granular_jax.dem.ramps.ramp` with a stop ramp that never detects
  (the detection test after every chunk), measured over the last ``--chunks`` chunks of a
  ramp that has recorded ``--ramp-history`` chunks already (a test whose cost grew with the
  recorded series would show here);
- ``cli``: ``granular-jax dem run PACKING --protocol steady --angle 24 --duration D`` as a
  subprocess, wall time from start to exit (import, compile, progress, checkpoints, files),
  for D = --cli-s with a cold compilation cache (``GRANULAR_JAX_CACHE`` in a fresh directory),
  then D and 2 x D with it warm (CPU time of the child): ``cli_total``, the rate of the longer
  warm run with everything, ``cli_marginal`` the rate of the extra D (without the fixed
  start-up cost), ``cli_start_up_cpu_s_cold/warm`` the fixed cost (imports, tracing,
  compiling or loading from the cache, files).

Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", type=float, default=20.0)
    ap.add_argument("--lx", type=float, default=20.0)
    ap.add_argument("--float64", action="store_true")
    ap.add_argument("--chunks", type=int, default=40, help="chunks per timed phase")
    ap.add_argument("--rounds", type=int, default=4, help="alternations of kernel and phase per phase")
    ap.add_argument("--ramp-history", type=int, default=400, help="chunks a ramp has recorded before it is timed")
    ap.add_argument("--cli-s", type=float, default=0.3, help="simulated seconds of the shorter CLI run")
    ap.add_argument("--no-cli", action="store_true")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", a.float64)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.sim import first_step as steps_done
    from granular_jax.dem.integrate import run_blocks_jit
    from granular_jax.dem.files import packing_meta, save_state
    from granular_jax.dem.measure import observe
    from granular_jax.dem.neighbors import capacities
    from granular_jax.dem.prepare import pour
    from granular_jax.dem.driver import advance, restart
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.steady import steady_measure
    from granular_jax.dem.system import Law, Units
    from granular_jax.params import Contact, Material
    from granular_jax.protocol import Protocol

    dtype = jnp.float64 if a.float64 else jnp.float32
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    # a poured packing (the synthetic lattice of bench_dem blows up within 0.2 s of flow:
    # fine for its few thousand steps, not for these phases), then flowing at 24 deg
    law = Law.from_si(Contact(), Material(), 0.1, 100.0)
    sim, _ = pour(a.h, a.lx, 0, law, Units.of(Material()), pour_s=0.4, dtype=dtype, log=lambda m: None)
    sim = restart(sim, Protocol.constant(24.0))
    n_mob = sim.chute.n_mobile
    kv("grains_mobile", n_mob)
    kv("dtype", "float64" if a.float64 else "float32")
    sim = advance(sim, 6)  # compile, compaction, reallocations
    jax.block_until_ready(sim.state.pos)
    dt_s = float(sim.law.dt) * sim.units.time
    chunk_s = sim.steps_per_chunk * dt_s
    cur = [sim]  # the state every phase goes on from (a Sim is immutable: each step returns the next)

    def timed(fn):
        """(CPU s, wall s, particle-steps) of fn(), redone if a reallocation (a recompile) fell in it."""
        for _ in range(3):
            jax.block_until_ready(cur[0].state.pos)
            n0, s0, t0, c0 = cur[0].n_realloc, steps_done(cur[0]), time.perf_counter(), time.process_time()
            fn()
            jax.block_until_ready(cur[0].state.pos)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if cur[0].n_realloc == n0:
                break
        return cpu, wall, n_mob * (steps_done(cur[0]) - s0)

    # kernel: the chunk alone, at the state, block length and table capacities of the phase it is
    # compared with, alternating with it (--rounds times a share of --chunks each): the layer
    # accelerates from rest, so later phases rebuild more often (shorter blocks) and carry wider
    # tables, and the load of a shared machine drifts; a kernel timed once would count both
    def kernel(n):
        """n chunks back to back on a copy of the state, discarded: this loop checks no flags
        (a stale table is not redone here), so its end state is not one to go on from.
        Returns (CPU s, wall s, particle-steps)."""
        sim = cur[0]
        kw = dict(observe=observe, n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps, skin=sim.skin,
                  schedule=sim.schedule)
        st = sim.state
        st = run_blocks_jit(st, sim.chute, sim.law, sim.protocol, sim.units.time, **kw)[0]  # compiled (warm)
        jax.block_until_ready(st.pos)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n):
            st, ser, flags = run_blocks_jit(st, sim.chute, sim.law, sim.protocol, sim.units.time, **kw)
        jax.block_until_ready(st.pos)
        return time.process_time() - c0, time.perf_counter() - t0, n_mob * n * sim.steps_per_chunk

    per = max(1, a.chunks // a.rounds)
    def go(step):
        """A phase's set-up or step as a call that moves ``cur`` on."""
        def run(*args):
            cur[0] = step(cur[0], *args)
        return run

    phases = dict(  # (set-up, fn(chunks)); each fn runs once untimed first (compiles at the phase's shapes)
        advance=(lambda: None, go(advance)),
        steady=(go(lambda s: restart(s, Protocol.constant(24.0))),
                go(lambda s, n: steady_measure(s, n * chunk_s, transient_fraction=0.0)[0])),
        ramp=(go(lambda s: advance(restart(s, Protocol.stop(1e-6, 1e-9, 24.0)), a.ramp_history)),  # never detects
              go(lambda s, n: ramp(s, max_duration_s=n * chunk_s)[0])))  # after a long recorded series
    rows, kernels = {}, {}
    for k, (setup, fn) in phases.items():
        setup()
        fn(2)
        b0, st0 = cur[0].block_steps, cur[0].n_stale
        tk, tp = np.zeros(3), np.zeros(3)
        for _ in range(a.rounds):
            tk += kernel(per)
            tp += timed(lambda fn=fn: fn(per))
        kernels[k], rows[k] = tk, tp
        sim = cur[0]
        kv(f"block_steps_{k}", f"{b0} -> {sim.block_steps} (tables (K, P, cell, W) {capacities(sim.state.contacts)}, "
           f"reallocations so far {sim.n_realloc}, chunks redone with shorter blocks (stale tables) "
           f"{sim.n_stale - st0})")
    k_cpu, k_wall, k_ps = kernels["advance"]
    kernel_ps = kernels["ramp"][2] / kernels["ramp"][0]  # the CLI's reference: its packing is the state after the ramp
    kv("particle_steps_per_s_kernel", f"{k_ps / k_cpu:.4g}")
    kv("wall_particle_steps_per_s_kernel", f"{k_ps / k_wall:.4g}")
    for k, (cpu, wall, ps) in rows.items():
        kc, _, kps = kernels[k]
        kv(f"particle_steps_per_s_kernel_at_{k}", f"{kps / kc:.4g}")
        kv(f"particle_steps_per_s_{k}", f"{ps / cpu:.4g}")
        kv(f"wall_particle_steps_per_s_{k}", f"{ps / wall:.4g}")
        kv(f"overhead_{k}", f"{100 * (kps / kc * cpu / ps - 1):+.1f} %")
    kv("chunk_cpu_ms_kernel", f"{1e3 * k_cpu / (a.rounds * per):.2f}")

    if a.no_cli:
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        sim = restart(cur[0], Protocol.constant(24.0))
        info = dict(h=a.h, lx=a.lx, seed=0, n_mobile=int(sim.chute.n_mobile), n_base=int(sim.chute.n_base))
        pk = os.path.join(tmp, "packing.npz")
        save_state(pk, sim, packing_meta(info, Material(), Contact(), 100.0, 0.1))
        walls = {}
        env = dict(os.environ, GRANULAR_JAX_CACHE=os.path.join(tmp, "cache"))  # a cold compilation cache first
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        for key, d in (("cold", a.cli_s), ("warm", a.cli_s), ("warm", 2 * a.cli_s)):
            out = os.path.join(tmp, f"run_{key}_{d:g}")
            cmd = [sys.executable, "-m", "granular_jax.cli", "dem", "run", pk, "--protocol", "steady", "--angle", "24",
                   "--duration", f"{d:g}", "--out", out, "--quiet"] + ([] if a.float64 else ["--float32"])
            t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run(cmd, check=True, env=env)
            c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            kv(f"cli_wall_s_{key}_{d:g}", f"{time.perf_counter() - t0:.2f}")
            walls[key, d] = (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)  # the child's CPU time
            with open(os.path.join(out, "result.json")) as f:
                steps = json.load(f)["simulated_s"] / dt_s
            kv(f"cli_cpu_s_{key}_{d:g}", f"{walls[key, d]:.2f}")
        ps_long, long_s = n_mob * 2 * a.cli_s / dt_s, walls["warm", 2 * a.cli_s]
        marginal = n_mob * a.cli_s / dt_s / (long_s - walls["warm", a.cli_s])
        start_up = {k: walls[k, a.cli_s] - n_mob * a.cli_s / dt_s / marginal for k in ("cold", "warm")}
        for k in ("cold", "warm"):
            kv(f"cli_start_up_cpu_s_{k}", f"{start_up[k]:.2f}")
        kv("particle_steps_per_s_cli_total", f"{ps_long / long_s:.4g}")
        kv("particle_steps_per_s_cli_marginal", f"{marginal:.4g}")
        kv("particle_steps_per_s_kernel_at_cli", f"{kernel_ps:.4g} (the kernel at the ramp's state, the packing's)")
        kv("overhead_cli_total", f"{100 * (kernel_ps * long_s / ps_long - 1):+.1f} %")
        kv("overhead_cli_marginal", f"{100 * (kernel_ps / marginal - 1):+.1f} %")
        for ratio in (1.5, 1.1):  # whole runs within ratio x the kernel from this simulated time on
            # CPU(T) = S + P / marginal against P / kernel, P = n_mob T / dt: T >= S k dt / (n_mob (r - k / m))
            excess = ratio - kernel_ps / marginal
            for k in ("cold", "warm"):
                t_from = start_up[k] * kernel_ps * dt_s / (n_mob * excess) if excess > 0 else float("inf")
                kv(f"cli_within_{ratio:g}x_kernel_from_s_{k}", f"{t_from:.3g}")
        kv("cli_steps_check", f"{steps:.0f}")
    _ = np
    return 0


if __name__ == "__main__":
    sys.exit(main())
