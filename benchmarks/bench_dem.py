"""DEM speed: particle-steps per second (mobile grains x steps / wall time, after compile)
of a 24 deg chute flow, single systems of about 400, 4000 and 20000 grains in float32 and
float64, and a vmapped batch of 8 packings of 400; peak memory. Prints `key: value` lines.

    python benchmarks/bench_dem.py [--quick] [--steps 2000] [--schedule-study]

Start configuration: a jittered lattice (no overlaps) over the rough base at the
stiffness used by the CLI (k / 100), moving with the steady 24 deg Bagnold profile
u(z) = u_top (1 - (1 - z/h)^{3/2}) (u_top = 0.76 m/s, benchmarks/dem_steady.py at h = 20 d),
so that the grains move as far per step as in the flow (that, through the skin, sets how
often the tables are rebuilt); warmed up (tables reallocated as needed), then timed.
--schedule-study also times the "cond" rebuild schedule (rebuild inside the step when the
motion bound is exceeded) single and vmapped. --only LABEL[,LABEL] runs just those cases.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time

import jax


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=3000)
    ap.add_argument("--schedule-study", action="store_true")
    ap.add_argument("--only", default=None, help="comma-separated labels, e.g. N4000_f32")
    ap.add_argument("--stiffness-scale", type=float, default=100.0)
    ap.add_argument("--skin", type=float, default=0.3, help="neighbour skin [d]")
    ap.add_argument("--u-top", type=float, default=0.76, help="surface velocity of the imposed profile [m/s]")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # float32 runs cast their arrays explicitly
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.params import Contact, Material
    from granular_jax.dem.prepare import build_chute
    from granular_jax.dem.runs import advance, new_sim, stack_members
    from granular_jax.protocol import Protocol
    from granular_jax.dem.system import Law, Units

    mat = Material()
    units = Units.of(mat)

    def lattice(h, lx, seed, dtype):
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
        u = a.u_top / units.velocity * (1.0 - (1.0 - zeta) ** 1.5)
        vel = np.where(np.arange(len(pos))[:, None] >= chute.n_base, np.stack([u, np.zeros_like(u)], 1), 0.0)
        return chute, jnp.asarray(pos, dtype), jnp.asarray(vel, dtype)

    def make(h, lx, seed, dtype):
        law = Law.from_si(Contact(), mat, 0.1, a.stiffness_scale).astype(dtype)
        chute, pos, vel = lattice(h, lx, seed, dtype)
        return chute, pos, vel, law

    only = None if a.only is None else set(a.only.split(","))

    def steps_done(sim):
        return int(np.asarray(sim.state.step).reshape(-1)[0])

    def timed(sim, n_mobile, label):
        advance(sim, max(1, a.warmup // sim.steps_per_chunk))  # compile + compaction + reallocations
        advance(sim, 1)  # compile of the final shapes
        jax.block_until_ready(sim.state.pos)
        for _attempt in range(4):  # a window with a reallocation times a recompile: redo it
            before, stale_before, s0 = sim.n_realloc, sim.n_stale, steps_done(sim)
            t0 = time.perf_counter()
            advance(sim, max(1, a.steps // sim.steps_per_chunk))
            jax.block_until_ready(sim.state.pos)
            wall = time.perf_counter() - t0
            if sim.n_realloc == before:
                break
        rate = n_mobile * (steps_done(sim) - s0) / wall  # steps counted: blocks may have changed length
        print(f"particle_steps_per_s_{label}: {rate:.4g}", flush=True)
        print(f"#   {label}: K={sim.state.contacts.capacity} block_steps={sim.block_steps} "
              f"reallocs={sim.n_realloc} stale_redos_in_window={sim.n_stale - stale_before} wall={wall:.2f}s",
              file=sys.stderr, flush=True)
        return rate

    def single(h, lx, dtype, label, schedule="fixed"):
        if only is not None and label not in only:
            return None
        chute, pos, vel, law = make(h, lx, 0, dtype)
        sim = new_sim(pos, vel, jnp.zeros(chute.n, dtype), chute, law, Protocol.constant(24.0), units,
                      schedule=schedule, skin=a.skin)
        return timed(sim, chute.n_mobile, label)

    def batch(b, h, lx, dtype, label, schedule="fixed"):
        if only is not None and label not in only:
            return None
        items = [make(h, lx, s, dtype) for s in range(b)]
        chute = stack_members([it[0] for it in items])
        pos = stack_members([it[1] for it in items])
        vel = stack_members([it[2] for it in items])
        law = stack_members([it[3] for it in items])
        prot = stack_members([Protocol.constant(24.0)] * b)
        sim = new_sim(pos, vel, jnp.zeros(pos.shape[:2], dtype), chute, law, prot, units,
                      schedule=schedule, skin=a.skin)
        return timed(sim, b * items[0][0].n_mobile, label)

    sizes = [("N400", 20, 20), ("N4000", 20, 200)] + ([] if a.quick else [("N20000", 40, 500)])
    for dt_name, dtype in (("f32", jnp.float32), ("f64", jnp.float64)):
        for name, h, lx in sizes:
            single(h, lx, dtype, f"{name}_{dt_name}")
    batch(8, 20, 20, jnp.float32, "batch8x400_f32")
    if a.schedule_study:
        single(20, 20, jnp.float32, "N400_f32_cond", schedule="cond")
        batch(8, 20, 20, jnp.float32, "batch8x400_f32_cond", schedule="cond")
    print(f"peak_rss_mb: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")


if __name__ == "__main__":
    main()
