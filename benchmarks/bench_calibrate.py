"""Calibration timings and recoveries (issue 4): prints `key: value` lines.

    python benchmarks/bench_calibrate.py [--quick] [--nonlocal]

Synthetic data from our own models at mu_s = 0.274, beta = 0.93: steady (eq 6, 3 thicknesses
x 7 angles), local (25 (I, mu) points), transient (u_top(t) of start and stop ramps at 10
deg/s). Times include compilation (a fresh process, as the CLI runs).

``--nonlocal`` (issue 13): the NGF calibration (mu_s, beta, A = 0.48) on the NGF model's own data:
steady (24 flows, 8-40 d, 21-26 deg; noiseless recovery, the 2 %-noise coverage of the standard
errors over trials, BIC against mu(I)), and the cases of the slow tests in tests/test_calibrate.py
(transient recovery from a start ramp at 10 d and a stop ramp at 12 d, 16 cells; the transient
loss's gradient against finite differences).
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity  # noqa: E402
from granular_jax import calibrate as C  # noqa: E402
from granular_jax import fitting as F  # noqa: E402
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


def nonlocal_main(quick: bool):
    """The NGF lines (data: :mod:`granular_jax.synthetic`); the transient cases are tests/test_calibrate.py's."""
    from granular_jax.rheology import Nonlocal
    from granular_jax.synthetic import nonlocal_steady_flows, nonlocal_transient_series

    true = dict(mu_s=0.274, beta=0.93, A=0.48)
    opt32, ngf = SolverOptions(n_cells=32), Nonlocal(g_min=0.0)

    def rep(prefix, r, t):
        print(f"{prefix}_fit_s: {t:.2f}")
        print(f"{prefix}_iterations: {r.iterations}")
        for k in true:
            print(f"{prefix}_{k}: {r.values[k]:.6f} +- {r.stderr[k]:.3g} (rel error {r.values[k] / true[k] - 1:+.2e})")

    t = time.perf_counter()
    data = nonlocal_steady_flows()
    print(f"nonlocal_steady_data_s: {time.perf_counter() - t:.2f} ({data['h_m'].size} flows, n_cells 32)")
    t = time.perf_counter()
    r = C.calibrate(steady=data, model="nonlocal", x0=dict(A=0.3), options=opt32, nonlocal_rheology=ngf)
    rep("nonlocal_steady_noiseless", r, time.perf_counter() - t)
    r64 = C.calibrate(steady=data, model="nonlocal", x0=dict(A=0.3), options=SolverOptions(n_cells=64),
                      nonlocal_rheology=ngf)
    print("nonlocal_steady_fit_n64_on_n32_data_rel_error_mu_s_beta_A: "
          + " ".join(f"{r64.values[k] / true[k] - 1:+.2e}" for k in true))
    rng = np.random.default_rng(0)
    n_trials, inside, d_bic, d_bic_null = (5 if quick else 40), 0, [], []
    t = time.perf_counter()
    u6 = np.asarray(steady_surface_velocity(np.deg2rad(data["angle_deg"]), data["h_m"], Rheology(), Material()))
    null_prefers = 0

    def both(st):
        kw = dict(steady=st, options=opt32, nonlocal_rheology=ngf)
        return C.calibrate(model="nonlocal", **kw), C.calibrate(model="local", **kw)

    for _ in range(n_trials):
        noisy = dict(data, u_top_m_s=data["u_top_m_s"] * (1 + 0.02 * rng.normal(size=u6.size)))
        rn, rl = both(noisy)
        inside += all(abs(rn.values[k] - true[k]) < 2 * rn.stderr[k] for k in true)
        d_bic.append(rl.bic - rn.bic)
        loc = dict(data, u_top_m_s=u6 * (1 + 0.02 * rng.normal(size=u6.size)))
        rn, rl = both(loc)
        d_bic_null.append(rl.bic - rn.bic)
        null_prefers += rn.bic < rl.bic
    print(f"nonlocal_steady_noise2pct_fraction_within_2stderr: {inside / n_trials:.2f} ({n_trials} trials)")
    print(f"nonlocal_steady_noise2pct_bic_local_minus_nonlocal_min_median: {min(d_bic):.1f} {np.median(d_bic):.1f}")
    print(f"eq6_data_noise2pct_bic_local_minus_nonlocal_median_max: {np.median(d_bic_null):.2f} {max(d_bic_null):.2f}")
    print(f"eq6_data_fraction_bic_prefers_nonlocal: {null_prefers / n_trials:.2f}")
    print(f"nonlocal_steady_trials_s: {time.perf_counter() - t:.1f}")

    opt16 = SolverOptions(n_cells=16)
    series = nonlocal_transient_series(options=opt16)
    print("nonlocal_transient_series: start 10 d + stop 12 d at 10 deg/s, 64 times each, n_cells 16")
    t = time.perf_counter()
    r = C.calibrate(transient=series, model="nonlocal", x0=dict(mu_s=0.3, beta=0.8, A=0.3), options=opt16)
    rep("nonlocal_transient_noiseless", r, time.perf_counter() - t)
    noisy = nonlocal_transient_series(0.05, seed=2, options=opt16)
    t = time.perf_counter()
    rn = C.calibrate(transient=noisy, model="nonlocal", x0=dict(mu_s=0.3, beta=0.8, A=0.3), options=opt16)
    rep("nonlocal_transient_noise5pct", rn, time.perf_counter() - t)
    rl = C.calibrate(transient=noisy, model="local", x0=dict(mu_s=0.3, beta=0.8), options=opt16)
    print(f"nonlocal_transient_noise5pct_bic_nonlocal_local: {rn.bic:.2f} {rl.bic:.2f} "
          f"(local fit mu_s {rl.mu_s:.4f}, beta {rl.beta:.4f})")

    opt = SolverOptions(n_cells=16, rtol=1e-7, atol=1e-9, max_steps=65536)  # the slow gradient test's case
    terms = [C.transient_term(nonlocal_transient_series(0.05, seed=4, options=opt16), Material(), opt, max_points=16,
                              ngf=Nonlocal())]
    p, names = dict(mu_s=0.28, beta=0.9, A=0.45), ("mu_s", "beta", "A")
    t = time.perf_counter()
    _, grad, _, _ = F.evaluate(terms, p, fit=names)
    fd = []
    for k in names:
        eps = 1e-4 * p[k]
        fd.append((F.evaluate(terms, dict(p, **{k: p[k] + eps}), fit=names)[0]
                   - F.evaluate(terms, dict(p, **{k: p[k] - eps}), fit=names)[0]) / (2 * eps))
    print("nonlocal_transient_grad_mu_s_beta_A: " + " ".join(f"{g:.6g}" for g in grad)
          + " (finite differences " + " ".join(f"{g:.6g}" for g in fd) + ")")
    print(f"nonlocal_transient_grad_s: {time.perf_counter() - t:.1f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--nonlocal", dest="ngf", action="store_true", help="the NGF calibration lines (issue 13)")
    a = ap.parse_args()
    if a.ngf:
        return nonlocal_main(a.quick)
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
