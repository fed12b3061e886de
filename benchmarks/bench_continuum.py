"""Continuum sweep timings (issue 2). Prints one ``key: value`` line per figure.

    python benchmarks/bench_continuum.py [--quick]

The default grid is the paper's Fig. 3: rates 0.1, 1, 10 deg/s x h/d = 10..150 step 10,
start (u_t = 0.1 m/s) and stop, 90 solves; --quick uses 3 thicknesses.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from granular_jax import Protocol  # noqa: E402
from granular_jax.continuum import threshold_angle  # noqa: E402
from granular_jax.sweep import sweep  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from numpy_reference import threshold_angle_numpy  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    hs = [10.0, 80.0, 150.0] if args.quick else list(np.arange(10.0, 151.0, 10.0))
    rates = [0.1, 1.0, 10.0]
    print(f"backend: {jax.default_backend()} devices: {len(jax.devices())}")
    for method in ("map", "vmap"):
        t0 = time.perf_counter()
        ds = sweep(hs, rates, method=method, progress=False)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        ds = sweep(hs, rates, method=method, progress=False)
        second = time.perf_counter() - t0
        n = int(ds.attrs["solves"])
        tag = "" if method == "map" else "_vmap"
        if method == "map":
            print(f"solves: {n}")
            per_solve_map_ms = 1e3 * second / n
        print(f"compile_s{tag}: {first - second:.2f}")
        print(f"sweep_compiled_s{tag}: {second:.3f}")
        print(f"per_solve_ms{tag}: {1e3 * second / n:.2f}")

    solve = jax.jit(threshold_angle)
    configs = [(p, r, h) for p in ("start", "stop") for r in rates for h in hs]
    jax.block_until_ready(solve(hs[0] * 0.75e-3, Protocol.make("start", 1.0)).theta_deg)
    t0 = time.perf_counter()
    for p, r, h in configs:
        jax.block_until_ready(solve(h * 0.75e-3, Protocol.make(p, r)).theta_deg)
    loop = time.perf_counter() - t0
    print(f"loop_per_solve_ms: {1e3 * loop / len(configs):.2f}")

    ref_cases = [("start", 1.0, 30.0), ("stop", 1.0, 30.0)] if args.quick else \
        [("start", 1.0, 30.0), ("stop", 1.0, 30.0), ("start", 0.1, 110.0), ("stop", 10.0, 110.0)]
    t0 = time.perf_counter()
    for p, r, h in ref_cases:
        threshold_angle_numpy(h, p, r, 0.1 if p == "start" else 0.0)
    numpy_ms = 1e3 * (time.perf_counter() - t0) / len(ref_cases)
    print(f"numpy_implicit_per_solve_ms: {numpy_ms:.1f}")
    print(f"speedup_vs_numpy: {numpy_ms / per_solve_map_ms:.0f}")

    if not args.quick:
        exe = shutil.which("granular-jax")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([exe, "sweep", "--out", tmp, "--quiet"], check=True, capture_output=True)
            print(f"cli_sweep_end_to_end_s: {time.perf_counter() - t0:.1f}")


if __name__ == "__main__":
    main()
