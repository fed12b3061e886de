"""A DEM ensemble on one device against the same ensemble spread over two host devices.

    python benchmarks/bench_spread.py [--chunks 3] [--packings P1 P2 ...]

The ensemble: the four prepared packings of ``studies/dem_precision/packings`` (4 x 395 grains,
float32), one vmapped batch (:func:`granular_jax.dem.batch.batch_sims`). Each case runs in its own
process, because the device count is fixed when JAX starts:

- ``one``: one device, one XLA thread (what ``dem`` commands use);
- ``sharded``: ``--xla_force_host_platform_device_count=2``, members split over the devices and
  the chunk run as one ``shard_map`` (``integrate.run_blocks_batch``);
- ``plain``: two devices, the chunk under a plain jit (the batched gathers then index across the
  devices' shards, and XLA all-gathers between them in every step).

Each case times ``--chunks`` chunks after one warm-up chunk. Measure with nothing else running.
Prints ``key: value`` lines: particle-steps/s and microseconds a step per case, and the count of
all-gathers in the compiled chunk.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKINGS = [os.path.join(ROOT, "studies", "dem_precision", "packings", f"pk{k}.npz") for k in range(4)]
THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def case(mode: str, packings, chunks: int) -> None:
    import jax

    jax.config.update("jax_enable_x64", False)
    import jax.numpy as jnp

    from granular_jax.dem import integrate
    from granular_jax.dem.batch import batch_sims
    from granular_jax.dem.driver import observe
    from granular_jax.dem.files import load_sim

    sim = batch_sims([load_sim(p, dtype=jnp.float32)[0] for p in packings])
    fn = integrate._run_blocks_batch_jit if mode == "plain" else integrate.run_blocks_batch
    kw = dict(observe=observe, n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps, skin=sim.skin,
              schedule=sim.schedule)
    args = (sim.chute, sim.law, sim.protocol, sim.units.time)
    st = fn(sim.state, *args, **kw)[0]
    jax.block_until_ready(st.pos)
    t0 = time.perf_counter()
    for _ in range(chunks):
        st = fn(st, *args, **kw)[0]
    jax.block_until_ready(st.pos)
    wall = time.perf_counter() - t0
    steps = chunks * sim.blocks_per_chunk * sim.block_steps
    b, n = len(packings), int(sim.chute.n_mobile)
    if mode == "plain":
        hlo = fn.lower(sim.state, *args, **kw).compile().as_text()
    elif mode == "sharded":
        f = integrate.sharded_blocks(sim.state.pos.sharding.mesh, observe, sim.blocks_per_chunk, sim.skin,
                                     sim.schedule)
        hlo = f.lower(sim.state, sim.chute, sim.law, sim.protocol, jnp.asarray(sim.units.time, jnp.float32),
                      jnp.asarray(sim.block_steps)).compile().as_text()
    else:
        hlo = ""
    print(f"{mode}_devices: {jax.device_count()}")
    print(f"{mode}_particle_steps_per_s: {b * n * steps / wall:.3g}")
    print(f"{mode}_us_per_step: {wall / steps * 1e6:.0f}")
    if hlo:
        gathers = len(re.findall(r"all-gather\(", hlo))
        print(f"{mode}_all_gathers_in_chunk: {gathers}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=3)
    ap.add_argument("--packings", nargs="+", default=PACKINGS)
    ap.add_argument("--case", choices=("one", "sharded", "plain"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.case:
        case(a.case, a.packings, a.chunks)
        return 0
    print(f"ensemble: {len(a.packings)} packings, {a.chunks} timed chunks, float32")
    for mode in ("one", "sharded", "plain"):
        flags = THREAD if mode == "one" else "--xla_force_host_platform_device_count=2 " + THREAD
        env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
        out = subprocess.run([sys.executable, __file__, "--case", mode, "--chunks", str(a.chunks), "--packings",
                              *a.packings], env=env, capture_output=True, text=True)
        if out.returncode:
            print(f"{mode}: failed: {out.stderr.strip().splitlines()[-1]}")
            continue
        sys.stdout.write(out.stdout)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
