"""DEM speed on a GPU (issue 10, section 1): particle-steps/s of the 24 deg sheared lattice of
benchmarks/bench_dem.py (same lattice, stiffness and timing code) at N = 1e4, 1e5 and 1e6
grains (float32) and for a vmapped batch of 64 x 4000. Prints `key: value` lines.

    python benchmarks/gpu_check.py            # on one GPU: under 8 minutes on an H100
    python benchmarks/gpu_check.py --smoke    # tiny sizes, any backend (a check that it runs)

Each case warms up (compile, the lattice's compaction and the reallocations it causes: each
reallocation is a recompile), then times ``--steps`` steps. A case that would start after
``--budget-s`` seconds of the whole run is skipped (printed as skipped), so the script ends in
time even if a compile is slow.
"""

from __future__ import annotations

import argparse
import time

import jax

from granular_jax.dem.timing import batch_sim, single_sim, timed

# (label, kind, h, lx, batch): N is about h * lx mobile grains
FULL = [("N1e4_f32", "single", 20, 500, 1), ("N1e5_f32", "single", 40, 2500, 1),
        ("N1e6_f32", "single", 100, 10000, 1), ("batch64x4000_f32", "batch", 20, 200, 64)]
SMOKE = [("N1e2_f32", "single", 5, 20, 1), ("N4e2_f32", "single", 20, 20, 1),
         ("batch4x100_f32", "batch", 5, 20, 4)]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (CPU check)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per case (default 2000, smoke 200)")
    ap.add_argument("--warmup", type=int, default=None, help="warm-up steps per case (default 2000, smoke 200)")
    ap.add_argument("--budget-s", type=float, default=420.0, help="start no case after this many seconds")
    ap.add_argument("--only", default=None, help="comma-separated labels")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # float32 runs cast their arrays explicitly
    import jax.numpy as jnp

    steps = a.steps or (200 if a.smoke else 2000)
    warmup = a.warmup or (200 if a.smoke else 2000)
    dev = jax.devices()[0]
    print(f"backend: {jax.default_backend()}")
    print(f"device: {getattr(dev, 'device_kind', str(dev))}")
    t_start = time.perf_counter()
    cases = SMOKE if a.smoke else FULL
    only = None if a.only is None else set(a.only.split(","))
    for label, kind, h, lx, b in cases:
        if only is not None and label not in only:
            continue
        elapsed = time.perf_counter() - t_start
        if elapsed > a.budget_s:
            print(f"particle_steps_per_s_{label}: skipped (budget {a.budget_s:g} s spent)", flush=True)
            continue
        t0 = time.perf_counter()
        if kind == "single":
            sim, n = single_sim(h, lx, jnp.float32)
        else:
            sim, n = batch_sim(b, h, lx, jnp.float32)
        print(f"n_mobile_{label}: {n}", flush=True)
        timed(sim, n, label, steps=steps, warmup=warmup)
        print(f"case_wall_s_{label}: {time.perf_counter() - t0:.1f}", flush=True)
    print(f"total_wall_s: {time.perf_counter() - t_start:.1f}")


if __name__ == "__main__":
    main()
