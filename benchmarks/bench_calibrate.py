"""Calibration timings and recoveries (issue 4): prints `key: value` lines.

    python benchmarks/bench_calibrate.py [--quick]

Synthetic data from our own models at mu_s = 0.274, beta = 0.93: steady (eq 6, 3 thicknesses
x 7 angles), local (25 (I, mu) points), transient (u_top(t) of start and stop ramps at 10
deg/s). Times include compilation (a fresh process, as the CLI runs).
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity  # noqa: E402
from granular_jax import calibrate as C  # noqa: E402
from granular_jax.continuum import SolverOptions, surface_velocity  # noqa: E402

TRUE = dict(mu_s=0.274, beta=0.93)


def report(prefix, r, t):
    print(f"{prefix}_fit_s: {t:.2f}")
    print(f"{prefix}_iterations: {r.iterations}")
    for k in TRUE:
        print(f"{prefix}_{k}: {r.values[k]:.6f}")
        print(f"{prefix}_{k}_stderr: {r.stderr[k]:.3g}")
        print(f"{prefix}_{k}_rel_error: {r.values[k] / TRUE[k] - 1:.2e}")
        if r.stderr[k] > 1e-9:
            print(f"{prefix}_{k}_z: {(r.values[k] - TRUE[k]) / r.stderr[k]:+.2f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    d, mat = 0.75e-3, Material()
    ang = np.repeat(np.arange(20.0, 27.0), 3)
    h = np.tile([20.0, 30.0, 40.0], 7) * d
    u = np.asarray(steady_surface_velocity(np.deg2rad(ang), h, Rheology(), mat))
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    r = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=u, d_m=d, phi=0.52), x0=dict(mu_s=0.35, beta=0.5))
    report("steady_noiseless", r, time.perf_counter() - t)
    inside, n_trials = 0, 10 if a.quick else 100
    for _trial in range(n_trials):
        un = u * (1 + 0.05 * rng.normal(size=u.size))
        r = C.calibrate(steady=dict(angle_deg=ang, h_m=h, u_top_m_s=un, d_m=d, phi=0.52, sigma=0.05 * u))
        inside += all(abs(r.values[k] - TRUE[k]) < 2 * r.stderr[k] for k in TRUE)
    print(f"steady_noise5pct_fraction_within_2stderr: {inside / n_trials:.2f} ({n_trials} trials)")
    I = np.linspace(0.02, 0.5, 25)
    t = time.perf_counter()
    r = C.calibrate(local=dict(I=I, mu=0.274 + 0.93 * I), x0=dict(mu_s=0.5, beta=0.3))
    report("local_noiseless", r, time.perf_counter() - t)

    opt = SolverOptions(n_cells=32 if a.quick else 64)
    cases = [("start", 20.0), ("stop", 30.0)] if a.quick else [("start", 20.0), ("start", 40.0), ("stop", 30.0),
                                                               ("stop", 60.0)]
    series_true = []
    for prot, hh in cases:
        ts = np.linspace(0.0, 1.2, 65)[1:]
        uu = np.asarray(surface_velocity(ts, hh * d, Protocol.make(prot, 10.0), Rheology(), mat, opt))
        series_true.append(dict(t_s=ts, u_top_m_s=uu, h_m=hh * d, protocol=prot, rate_deg_s=10.0,
                                sigma_m_s=0.05 * np.max(np.abs(uu))))
    print(f"transient_series: {len(cases)} ramps x 64 times, n_cells {opt.n_cells}")
    t = time.perf_counter()
    r = C.calibrate(transient=series_true, x0=dict(mu_s=0.3, beta=0.8), options=opt)
    report("transient_noiseless", r, time.perf_counter() - t)
    noisy = [dict(s, u_top_m_s=s["u_top_m_s"] + s["sigma_m_s"] * rng.normal(size=s["t_s"].size)) for s in series_true]
    t = time.perf_counter()
    r = C.calibrate(transient=noisy, x0=dict(mu_s=0.3, beta=0.8), options=opt)
    report("transient_noise5pct", r, time.perf_counter() - t)


if __name__ == "__main__":
    main()
