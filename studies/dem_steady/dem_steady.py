"""Steady chute flow on the small chute (L_x = 20 d, h = 20 d): u_top at 22 and 24 deg, its
stiffness sensitivity and the Bagnold exponent of the 24 deg profile. Prints `key: value`.

    python studies/dem_steady/dem_steady.py [--duration 4] [--members 2] [--stiffness 1000]
        [--compare-stiffness 100] [--h 20] [--lx 20]

Each member is poured (seed s, theta = 0) and then run at the angle, the members of one
angle as one vmapped batch. Steady criterion: the window is the second half of the run; the
mean u_top of its two halves must agree within 5 % (``drift``, printed per member). The
spread is the sample standard deviation over members (``_std_members``) and the mean over
the window of the within-run standard deviation of u_top (``_std_time``). The stiffness
sensitivity is member 0 at 24 deg re-run from the same pour at the second stiffness for the
same simulated time. Bagnold: u = u_s - A x^p over 20-80 % of the overburden depth x on the
ensemble profile at 24 deg (granular_jax.dem.measure.bagnold_fit); --profile-out writes that
profile as CSV (SI) so the fit can be redone.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=4.0, help="simulated seconds per steady run")
    ap.add_argument("--members", type=int, default=2)
    ap.add_argument("--stiffness", type=float, default=1000.0)
    ap.add_argument("--compare-stiffness", type=float, default=100.0)
    ap.add_argument("--angles", type=float, nargs="+", default=[22.0, 24.0])
    ap.add_argument("--h", type=float, default=20.0)
    ap.add_argument("--lx", type=float, default=20.0)
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--profile-out", default=None, help="write the 24 deg ensemble profile here (CSV)")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from granular_jax.params import Contact, Material
    from granular_jax.dem.measure import bagnold_fit, surface_height
    from granular_jax.io import write_csv
    from granular_jax.dem.prepare import pour
    from granular_jax.dem.batch import ensemble_steady
    from granular_jax.dem.steady import steady_measure
    from granular_jax.dem.system import Law, Units
    from granular_jax.protocol import Protocol

    mat, con = Material(), Contact()
    units = Units.of(mat)
    log = (lambda m: print("# " + m, file=sys.stderr, flush=True))

    def poured(scale, seed):
        law = Law.from_si(con, mat, 0.1, scale)
        return pour(a.h, a.lx, seed, law, units, pour_s=0.4, log=log)[0]

    t0 = time.time()
    base = [poured(a.stiffness, s) for s in range(a.members)]
    tag = f"{a.stiffness:g}"
    for ang in a.angles:
        t1 = time.time()
        r = ensemble_steady(base, ang, a.duration)
        k = f"u_top_{ang:g}deg_k{tag}"
        print(f"{k}_m_s: {r['mean_m_s']:.4g}")
        print(f"{k}_std_members_m_s: {r['std_m_s']:.3g}")
        print(f"{k}_std_time_m_s: {float(np.mean(r['u_top_std_m_s'])):.3g}")
        print(f"{k}_members_m_s: {' '.join(f'{v:.4g}' for v in np.atleast_1d(r['u_top_m_s']))}")
        print(f"{k}_drift: {' '.join(f'{v:.3f}' for v in np.atleast_1d(r['drift']))}")
        print(f"{k}_steady: {bool(np.all(r['steady']))}")
        print(f"{k}_window_s: {r['window_s'][0].reshape(-1)[0]:.3f}-{r['window_s'][1].reshape(-1)[0]:.3f}")
        log(f"{ang:g} deg: wall {time.time() - t1:.0f} s")
        if ang == 24.0:
            pr = r["profiles"]
            hs = surface_height(pr["z"], pr["phi"])
            f = bagnold_fit(pr["z"], pr["u"], pr["phi"], 1.5)
            print(f"bagnold_exponent_24deg_k{tag}: {f['p']:.3f}")
            print(f"bagnold_r2_24deg_k{tag}: {f['r2']:.4f}")
            print(f"bagnold_depth_d: {f['H']:.2f}")
            print(f"bagnold_h_surface_d: {hs:.2f}")
            if a.profile_out:
                write_csv(a.profile_out, [dict(z_over_d=float(pr["z"][i]), u_m_s=float(pr["u"][i] * units.velocity),
                                               phi=float(pr["phi"][i]), I=float(pr["I"][i]), mu=float(pr["mu"][i]))
                                          for i in range(len(pr["z"]))])
            u_ref = float(np.atleast_1d(r["u_top_m_s"])[0])
    if not a.skip_compare and 24.0 in a.angles:
        t1 = time.time()
        sim = poured(a.compare_stiffness, 0)
        _, r = steady_measure(sim.replace(protocol=Protocol.constant(24.0)), a.duration)
        u2 = float(r["u_top_m_s"])
        tag2 = f"{a.compare_stiffness:g}"
        print(f"u_top_24deg_member0_k{tag}_m_s: {u_ref:.4g}")
        print(f"u_top_24deg_member0_k{tag2}_m_s: {u2:.4g}")
        print(f"u_top_24deg_member0_k{tag2}_drift: {float(r['drift']):.3f}")
        print(f"u_top_rel_change_k{tag2}_vs_k{tag}: {(u2 - u_ref) / u_ref:+.3f}")
        log(f"stiffness comparison: wall {time.time() - t1:.0f} s")
    print(f"wall_s: {time.time() - t0:.0f}")


if __name__ == "__main__":
    main()
