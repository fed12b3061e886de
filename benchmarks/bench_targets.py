"""The DEM speed targets of issue 30, each beside LAMMPS on the same packing, in one run.

    python benchmarks/bench_targets.py [--duration 1.0] [--packings 4] [--no-large] [--no-lammps]

- ``dem run`` end to end, as a user types it: ``granular-jax dem run PACKING --protocol steady
  --angle 24 --duration D`` as a subprocess on its defaults (float64; one XLA thread unless
  ``XLA_FLAGS`` is set: ``granular_jax.cli.common.dem_threads``), wall time from start to exit
  (imports, compile, progress, checkpoints, files), with a
  cold compilation cache (a fresh ``GRANULAR_JAX_CACHE``) and warm; the same with ``--float32``;
  and an ensemble of ``--packings`` packings in one program (``dem run P1 ... Pn``). Particle-steps
  = mobile grains x steps (D / dt) x packings. Targets: 8e6 for one packing on its defaults,
  1.5e7 for four.
- LAMMPS on packing 0 (one process, float64; the same contact law, stiffness, base and dt), the
  loop time of a D-second steady run.
- the kernel at N = 4000 and N = 20 000 (float32, one core: ``benchmarks/bench_dem.py``'s cases):
  target N = 20 000 within 10 % of N = 4000.

The packings: about 395 grains (h = 20.7 d, L_x = 20 d, stiffness / 100, the issue's case), poured
for 0.4 s in float64 by :func:`granular_jax.dem.prepare.pour` (not the settle-and-flow protocol of
``dem prepare``, which takes 13 CPU-minutes a packing; the speed of a flow at 24 deg does not
depend on it). Measure with nothing else running. Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def kv(k, v):
    print(f"{k}: {v}", flush=True)


def make_packings(directory, n, h=20.7, lx=20.0):
    """n poured packings (seeds 0..n-1) as packing files; returns (paths, the first as a Sim, mobile grains, dt [s])."""
    from granular_jax.dem.driver import restart
    from granular_jax.dem.files import packing_meta, save_state
    from granular_jax.dem.prepare import pour
    from granular_jax.dem.system import Law, Units
    from granular_jax.params import Contact, Material
    from granular_jax.protocol import Protocol

    law = Law.from_si(Contact(), Material(), 0.1, 100.0)
    paths, first = [], None
    for s in range(n):
        sim, _ = pour(h, lx, s, law, Units.of(Material()), pour_s=0.4, log=lambda m: None)
        sim = restart(sim, Protocol.constant(24.0))
        info = dict(h=h, lx=lx, seed=s, n_mobile=int(sim.chute.n_mobile), n_base=int(sim.chute.n_base))
        p = os.path.join(directory, f"pk{s}.npz")
        save_state(p, sim, packing_meta(info, Material(), Contact(), 100.0, 0.1))
        paths.append(p)
        first = first or sim
    return paths, first, int(first.chute.n_mobile), float(first.law.dt) * first.units.time


def cli_run(packings, duration, out, env, extra=()):
    """Wall seconds of one ``dem run`` subprocess and its simulated seconds."""
    cmd = [sys.executable, "-m", "granular_jax.cli", "dem", "run", *packings, "--protocol", "steady", "--angle", "24",
           "--duration", f"{duration:g}", "--out", out, "--quiet", *extra]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    with open(os.path.join(out, "result.json")) as f:
        return wall, float(json.load(f)["simulated_s"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds of each dem run")
    ap.add_argument("--packings", type=int, default=4)
    ap.add_argument("--no-large", action="store_true", help="skip the N = 4000 / 20 000 kernel")
    ap.add_argument("--no-lammps", action="store_true")
    ap.add_argument("--from", dest="files", nargs="+", default=None,
                    help="these packing files (``dem prepare``'s) instead of poured ones")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import platform

    kv("machine", f"{platform.machine()}, {os.cpu_count()} cores")
    kv("date", time.strftime("%Y-%m-%d"))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.process_time()
        if a.files:
            from granular_jax.dem.files import load_sim

            paths = a.files
            a.packings = len(paths)
            sim0 = load_sim(paths[0])[0]
            n_mob, dt_s = int(sim0.chute.n_mobile), float(sim0.law.dt) * sim0.units.time
        else:
            paths, sim0, n_mob, dt_s = make_packings(tmp, a.packings)
        kv("packings_cpu_s", f"{time.process_time() - t0:.1f}")
        kv("grains_mobile", n_mob)
        env = dict(os.environ, GRANULAR_JAX_CACHE=os.path.join(tmp, "cache"))
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        for prec, extra in (("float64", ()), ("float32", ("--float32",))):
            for cache in ("cold", "warm"):
                wall, sim_s = cli_run(paths[:1], a.duration, os.path.join(tmp, f"{prec}_{cache}"), env, extra)
                rate = n_mob * sim_s / dt_s / wall
                kv(f"dem_run_1_packing_{prec}_{cache}_wall_s", f"{wall:.1f}")
                kv(f"dem_run_1_packing_{prec}_{cache}_particle_steps_per_s", f"{rate:.4g}")
            wall, sim_s = cli_run(paths, a.duration, os.path.join(tmp, f"{prec}_ens"), env, extra)
            rate = a.packings * n_mob * sim_s / dt_s / wall
            kv(f"dem_run_{a.packings}_packings_{prec}_warm_wall_s", f"{wall:.1f}")
            kv(f"dem_run_{a.packings}_packings_{prec}_warm_particle_steps_per_s", f"{rate:.4g}")
        if not a.no_lammps:
            from granular_jax.dem.timing import lammps_run
            from granular_jax.protocol import Protocol

            _, _, loops = lammps_run(sim0, Protocol.constant(24.0), a.duration, sample_every=1000)
            steps = round(a.duration / dt_s)
            kv("lammps_1_packing_float64_particle_steps_per_s", f"{n_mob * steps / loops[-1]:.4g}")
    if not a.no_large:
        import jax.numpy as jnp

        from granular_jax.dem.timing import single_sim, timed

        rates = {}
        for label, h, lx in (("N4000", 20, 200), ("N20000", 40, 500)):
            sim, n = single_sim(h, lx, jnp.float32)
            rates[label] = timed(sim, n, f"kernel_{label}_f32", steps=4000, warmup=6000, out=lambda s: None)
            kv(f"kernel_{label}_float32_particle_steps_per_s", f"{rates[label]:.4g}")
        kv("kernel_N20000_over_N4000", f"{rates['N20000'] / rates['N4000']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
