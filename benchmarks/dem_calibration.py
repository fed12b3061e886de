"""The DEM calibration, reduced scale: DEM flow curves -> granular-jax calibrate (local and
steady losses) -> DEM start/stop ramps -> granular-jax compare. Prints `key: value` lines.

    python benchmarks/dem_calibration.py --out /tmp/demcal/run --float32 [--h 20,30] [--angle 21:26:2.5]
        [--lx 20] [--packings 2] [--stiffness-scale 3e4] [--duration 0.3] [--rates 30,60]

Defaults are sized for a shared 2-core CPU (about 30 minutes at ~1.5e5 particle-steps/s):
L_x = 20 d (40 d is --lx 40, about twice the time), h = 20 and 30 d, three angles 21-26 deg,
two packings, stiffness / 3e4 (E/p about 80 at the base of the thickest layer), 0.3 s per
ladder step (0.6 s for the top angle), ramps at 30 and 60 deg/s (start from rest at 18 deg).
Nothing is tuned towards the paper's mu_s = 0.274, beta = 0.93. These defaults are short of
steady; the steady calibration in the README (L_x = 40 d, stiffness / 1e4, 1.5 s per angle) and
its commands are in docs/dem_calibration/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def sh(cmd):
    print("# $ " + " ".join(cmd), flush=True)
    r = subprocess.run(cmd, capture_output=True, text=True)
    sys.stdout.write("".join("# " + ln + "\n" for ln in r.stdout.splitlines()))
    if r.returncode != 0:
        sys.stdout.write("".join("# " + ln + "\n" for ln in r.stderr.splitlines()[-5:]))
    sys.stdout.flush()
    return r.returncode


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--h", default="20,30")
    ap.add_argument("--angle", default="21:26:2.5")
    ap.add_argument("--lx", type=float, default=20.0)
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--stiffness-scale", type=float, default=3e4)
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--rates", default="30,60")
    ap.add_argument("--start-theta0", type=float, default=18.0)
    ap.add_argument("--flow-s", type=float, default=0.15, help="preparation: flow at 24 deg [s]")
    ap.add_argument("--settle-s", type=float, default=0.25, help="preparation: settle at 8 deg (at most) [s]")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--skip-dem", action="store_true", help="reuse OUT/flow (runs.csv, local.csv, angles.csv)")
    a = ap.parse_args(argv)
    import jax
    if not a.float32:
        jax.config.update("jax_enable_x64", True)
    from granular_jax._checks import parse_numbers
    from granular_jax.dem.flowcurve import flow_curve, start_stop_angles
    from granular_jax.dem.settings import Settings

    flow = os.path.join(a.out, "flow")
    os.makedirs(flow, exist_ok=True)
    st = Settings(lx=a.lx, packings=a.packings, stiffness_scale=a.stiffness_scale, duration_s=a.duration, pour_s=0.3,
                  flow_s=a.flow_s, settle_s=a.settle_s, float32=a.float32,
                  steady_window_s=0)  # a fixed --flow-s flow stage, as when the tables were made
    h_list, angles = parse_numbers("h", a.h), parse_numbers("angle", a.angle)
    rates = parse_numbers("rates", a.rates)
    print(f"lx_over_d: {a.lx:g}\nh_over_d: {a.h}\nangles_deg: {a.angle}\npackings: {a.packings}\n"
          f"stiffness_scale: {a.stiffness_scale:g}\nduration_s: {a.duration:g}\nrates_deg_s: {a.rates}", flush=True)
    t0 = time.perf_counter()
    if not a.skip_dem:
        runs, local, kept = flow_curve(h_list, angles, st, out=flow, progress=False, keep=True,
                                       log=lambda m: print("# " + m, flush=True))
        t_flow = time.perf_counter() - t0
        print(f"runs: {len(runs)}\nruns_flowing: {sum(r['flowing'] for r in runs)}\n"
              f"runs_steady: {sum(r['steady'] for r in runs)}\nlocal_bins: {len(local)}\n"
              f"wall_flow_curve_s: {t_flow:.0f}", flush=True)
        for r in runs:
            print(f"# run {r['run']}: h = {r['h_over_d']:g} d, theta = {r['angle_deg']:g}, packing {r['packing']}: "
                  f"u_top = {r['u_top_m_s']:.4f} +- {r['u_top_std_m_s']:.4f} m/s, drift {r['drift']:.3f}, "
                  f"phi = {r['phi']:.3f}, I = {r['I_mean']:.3f}, mu = {r['mu_mean']:.3f}, "
                  f"flowing {r['flowing']}, steady {r['steady']}", flush=True)
    for loss in ("local", "steady"):
        cal = os.path.join(a.out, f"cal_{loss}")
        rc = sh(["granular-jax", "calibrate", "--runs", os.path.join(flow, "runs.csv"), "--local",
                 os.path.join(flow, "local.csv"), "--loss", loss, "--out", cal])
        if rc == 0:
            with open(os.path.join(cal, "calibration.json")) as f:
                c = json.load(f)
            for k in ("mu_s", "beta", "mu_s_stderr", "beta_stderr"):
                print(f"{loss}_{k}: {c[k]:.4g}")
            print(f"{loss}_points: {c['n_points']}", flush=True)
    if not a.skip_dem:
        t1 = time.perf_counter()
        rows = start_stop_angles(kept, rates, st, start_theta0=a.start_theta0, out=flow, progress=False)
        print(f"ramps: {len(rows)}\nramps_detected: {sum(r['detected'] for r in rows)}\n"
              f"wall_ramps_s: {time.perf_counter() - t1:.0f}", flush=True)
        for r in rows:
            print(f"# {r['protocol']} h = {r['h_over_d']:g} d, {r['rate_deg_s']:g} deg/s, packing {r['packing']}: "
                  f"theta = {r['theta_deg']:.2f} deg (detected {r['detected']})", flush=True)
    for loss in ("local", "steady"):
        cal = os.path.join(a.out, f"cal_{loss}", "calibration.json")
        if os.path.isfile(cal) and os.path.isfile(os.path.join(flow, "angles.csv")):
            cmp_dir = os.path.join(a.out, f"compare_{loss}")
            if sh(["granular-jax", "compare", "--dem-angles", os.path.join(flow, "angles.csv"), "--calibration", cal,
                   "--out", cmp_dir]) == 0:
                from granular_jax.io import read_csv
                g = read_csv(os.path.join(cmp_dir, "compare.csv"))
                for i in range(len(g["protocol"])):
                    print(f"compare_{loss}_{g['protocol'][i]}_h{g['h_over_d'][i]:g}_rate{g['rate_deg_s'][i]:g}: "
                          f"dem {g['mean'][i]:.2f} +- {g['std'][i]:.2f} deg (n={int(g['n'][i])}), "
                          f"continuum {g['theta_continuum_deg'][i]:.2f} deg")
    print(f"wall_total_s: {time.perf_counter() - t0:.0f}", flush=True)


if __name__ == "__main__":
    main()
