"""What a DEM step and a table rebuild cost, fitted over block lengths; and the rebuild's parts.

    python benchmarks/bench_rebuild.py [--h 20.7] [--lx 20] [--float64]

One chute (``granular_jax.dem.timing.single_sim``: the lattice flowing with the 24 deg Bagnold
profile, stiffness / 100), advanced 6 chunks, then the jitted chunk run from that state with
blocks of 25, 50, 100 and 200 steps (4000 steps each, two repeats, the best kept). The time per
step t(b) = t_step + t_rebuild / b is fitted by least squares. Then each part of
``neighbors.rebuild`` is jitted alone and timed over 50 calls (best of 3). Run pinned to one core
with one XLA thread (``taskset -c 1``, ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1"``). Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", type=float, default=20.7)
    ap.add_argument("--lx", type=float, default=20.0)
    ap.add_argument("--float64", action="store_true")
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", a.float64)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem import integrate, neighbors as nb, timing
    from granular_jax.dem.driver import advance, observe

    dtype = jnp.float64 if a.float64 else jnp.float32
    sim, n_mobile = timing.single_sim(a.h, a.lx, dtype)
    sim = advance(sim, 6)
    c, pos, ch, skin = sim.state.contacts, sim.state.pos, sim.chute, sim.skin
    print(f"grains: {ch.n} ({n_mobile} mobile), {jnp.dtype(dtype).name}")
    print(f"capacities: K {c.nbrs.idx.shape[-1]}, W {c.hidx.shape[0]}, P {c.bi.shape[0]}")
    args = (sim.chute, sim.law, sim.protocol, sim.units.time)
    best = {}
    for _ in range(2):
        for bs in (25, 50, 100, 200):
            kw = dict(observe=observe, n_blocks=4000 // bs, block_steps=bs, skin=skin, schedule=sim.schedule)
            st = integrate.run_blocks_jit(sim.state, *args, **kw)[0]
            jax.block_until_ready(st.pos)
            t0 = time.perf_counter()
            st, _, flags = integrate.run_blocks_jit(sim.state, *args, **kw)
            jax.block_until_ready(st.pos)
            us = (time.perf_counter() - t0) / 4000 * 1e6
            best[bs] = min(best.get(bs, np.inf), us)
            print(f"block_{bs}_us_per_step: {us:.1f} (motion ratio {float(flags['motion']):.2f})", flush=True)
    b = np.array(sorted(best))
    fit = np.linalg.lstsq(np.stack([np.ones(b.size), 1.0 / b], 1), np.array([best[k] for k in b]), rcond=None)[0]
    print(f"step_us: {fit[0]:.1f}")
    print(f"rebuild_us: {fit[1]:.0f}")
    print(f"rebuild_in_steps: {fit[1] / fit[0]:.1f}")
    print(f"rebuild_share_at_200_steps: {fit[1] / 200 / (fit[0] + fit[1] / 200):.3f}")

    def part(name, f, *xs):
        f = jax.jit(f)
        jax.block_until_ready(f(*xs))
        t = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(50):
                r = f(*xs)
            jax.block_until_ready(r)
            t = min(t, (time.perf_counter() - t0) / 50)
        print(f"part_{name}_us: {t * 1e6:.0f}", flush=True)

    part("call_overhead", lambda p: p + 1, pos)
    part("rebuild_whole", lambda c, p: nb.rebuild(c, p, ch, skin), c, pos)
    part("jax_md_table", lambda c, p: nb._jax_md(c.nbrs.update, p), c, pos)
    part("half_table", lambda c, p: nb.half_tables(ch, c.nbrs.idx, p, skin, c.hidx.shape[0]), c, pos)
    part("history_grains", lambda c: nb.match_dense(c.nbrs.idx, c.shear, c.hidx.T), c)
    part("history_base", lambda c: nb.match_sparse(c.bi, c.bk, c.bshear, c.bi, c.bk, ch.n), c)
    part("base_candidates", lambda p: nb.base_candidates(p, ch, skin, c.bi.shape[0]), pos)
    part("slot_constants", lambda c: (nb.slot_constants(ch, c.nbrs.idx), nb.slot_constants(ch, c.hidx.T)), c)


if __name__ == "__main__":
    main()
