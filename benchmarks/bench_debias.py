"""Debias timings and recoveries (issue 5): prints `key: value` lines.

    python benchmarks/bench_debias.py [--quick]

20 synthetic measurements from our own continuum model at mu_s = 0.3, beta = 0.8 (h = 10,
20, 40, 80, 120 d; 1 and 10 deg/s; start with u_t = 0.1 m/s and stop), fitted noiseless
and with 0.2 deg noise. Times include compilation (a fresh process, as the CLI runs).
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from granular_jax.continuum import SolverOptions  # noqa: E402
from granular_jax.debias import debias  # noqa: E402
from granular_jax.synthetic import model_angles  # noqa: E402

TRUE = dict(mu_s=0.3, beta=0.8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    opt = SolverOptions(n_cells=32 if a.quick else 64)
    hs = (10.0, 40.0, 120.0) if a.quick else (10.0, 20.0, 40.0, 80.0, 120.0)
    data = model_angles(hs=hs, options=opt)
    n = len(data["theta_deg"])
    print(f"measurements: {n} (n_cells {opt.n_cells})")
    for name, d in (("noiseless", data),
                    ("noise0.2deg", dict(data, theta_deg=data["theta_deg"]
                                         + 0.2 * np.random.default_rng(1).normal(size=n),
                                         theta_std_deg=np.full(n, 0.2)))):
        t = time.perf_counter()
        r = debias(d, options=opt)
        print(f"{name}_fit_s: {time.perf_counter() - t:.2f}")
        print(f"{name}_iterations: {r.fit.iterations}")
        for k in TRUE:
            v, s = r.fit.values[k], r.fit.stderr[k]
            print(f"{name}_{k}: {v:.6f}")
            print(f"{name}_{k}_stderr: {s:.3g}")
            print(f"{name}_{k}_rel_error: {v / TRUE[k] - 1:.2e}")
            if s > 1e-8:
                print(f"{name}_{k}_z: {(v - TRUE[k]) / s:+.2f}")
        print(f"{name}_theta_repose_deg: {r.theta_repose_deg:.4f} +- {r.theta_repose_stderr_deg:.4f}")
        print(f"{name}_warnings: {len(r.warnings)}")


if __name__ == "__main__":
    main()
