"""Stiffness convergence of the DEM (issue 10, section 2): one table, ``studies/dem_stiffness/``.

    python studies/dem_stiffness/dem_stiffness.py --scales 1e4,1e3,1e2 [--float32] [--out studies/dem_stiffness]
    python studies/dem_stiffness/dem_stiffness.py --table            # the markdown table of the CSV

On L_x = 20 d, h = 20 d, two packings (seeds 0 and 1000) run as one vmapped batch, for each
stiffness scale (Table I's k_n, k_t divided by it, gamma by its square root), in this order:

1. ``pour``: random pour at theta = 0 (until at rest, at most --pour-s);
2. ``s24``: steady run at 24 deg from rest for --steady24-s; window the last half
   (:func:`granular_jax.dem.steady.steady_measure`: u_top mean, drift between the window's
   halves, steady = flowing and |drift| < 5 %), bulk profiles (margin 2 d, phi >= 0.3);
3. ``s22``: steady run at 22 deg from the end of s24 for --steady22-s (a descending ladder,
   as ``dem flow-curve``), window the last half;
4. ``stop``: stop ramp from the steady flow at the end of s24: 24 deg, -10 deg/s, detected
   when the windowed u_top < u_stop = 7e-4 m/s;
5. ``settle``: from the stopped layer, at 8 deg until every member's rms and surface
   velocities are below 1e-4 m/s (at most 1 s);
6. ``start``: start ramp from rest at 8 deg, +10 deg/s, detected when u_top > u_t = 0.1 m/s.

The local (I, mu) fit: :func:`granular_jax.calibrate.local_term` / ``least_squares`` on the
bulk bins of both steady runs and both packings (mu = mu_s + beta I, standard errors from
the Gauss-Newton covariance).

Output: ``stiffness.csv`` gets one row per (stiffness, precision, quantity) as soon as it is
measured (value, the two packings' values, their sample standard deviation, steadiness,
wall and CPU time of the stages that made it); a rerun skips the rows already there
(resume), each stage's state is an npz record in ``OUT/state/`` so a resumed run restarts at the
first missing stage. Prints ``key: value`` lines; tqdm progress per stage on stderr.
"""

# ruff: noqa: B023  (the stage closures are called within their own loop iteration)
from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time

COLUMNS = ("stiffness_scale", "dtype", "quantity", "value", "std", "m0", "m1", "stderr", "steady", "drift",
           "mu_minus_tan", "simulated_s", "wall_s", "cpu_s", "note")
QUANTITIES = ("u_top_24_m_s", "u_top_22_m_s", "theta_stop_deg", "theta_start_deg", "fit_mu_s", "fit_beta")


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="1e4,1e3,1e2", help="stiffness scales, run in this order")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--h", type=float, default=20.0)
    ap.add_argument("--lx", type=float, default=20.0)
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--pour-s", type=float, default=0.4)
    ap.add_argument("--steady24-s", type=float, default=5.0)
    ap.add_argument("--steady22-s", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=10.0, help="deg/s")
    ap.add_argument("--settle-s", type=float, default=1.0)
    ap.add_argument("--out", default="studies/dem_stiffness")
    ap.add_argument("--table", action="store_true", help="print the markdown table of OUT/stiffness.csv and exit")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def read_rows(path):
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def append_row(path, row):
    new = not os.path.isfile(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in COLUMNS})
        f.flush()
        os.fsync(f.fileno())


def table(path) -> str:
    """Markdown: one line per quantity, one column per (stiffness, precision); the relative
    difference of each float32 figure from the stiffest float32 one (angles: in deg)."""
    rows = read_rows(path)
    keys = sorted({(float(r["stiffness_scale"]), r["dtype"]) for r in rows}, key=lambda k: (k[1], -k[0]))
    val = {(float(r["stiffness_scale"]), r["dtype"], r["quantity"]): r for r in rows}
    head = "| quantity | " + " | ".join(f"/ {s:g} {d}" for s, d in keys) + " |"
    lines = [head, "|" + "---|" * (len(keys) + 1)]
    for q in QUANTITIES:
        cells = []
        for k in keys:
            r = val.get(k + (q,))
            if r is None:
                cells.append("-")
                continue
            v, sd = float(r["value"]), r["std"] or r["stderr"]
            cells.append(f"{v:.4g} +- {float(sd):.2g}" if sd not in ("", "nan") else f"{v:.4g}")
        lines.append(f"| {q} | " + " | ".join(cells) + " |")
    for dt in sorted({k[1] for k in keys}):
        ks = [k for k in keys if k[1] == dt]
        stiff = min(k[0] for k in ks)
        lines.append("")
        lines.append(f"{dt}: difference from the stiffest measured (/ {stiff:g}), relative [%] "
                     "(angles also in deg)")
        lines.append("| quantity | " + " | ".join(f"/ {s:g}" for s, _ in ks) + " |")
        lines.append("|" + "---|" * (len(ks) + 1))
        for q in QUANTITIES:
            ref = val.get((stiff, dt, q))
            cells = []
            for k in ks:
                r = val.get(k + (q,))
                if r is None or ref is None:
                    cells.append("-")
                elif q.startswith("theta"):
                    dv = float(r["value"]) - float(ref["value"])
                    cells.append(f"{dv:+.2f} deg ({100 * dv / float(ref['value']):+.1f} %)")
                else:
                    cells.append(f"{100 * (float(r['value']) / float(ref['value']) - 1):+.1f} %")
            lines.append(f"| {q} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    a = _args(argv)
    csv_path = os.path.join(a.out, "stiffness.csv")
    if a.table:
        print(table(csv_path))
        return 0
    import jax

    jax.config.update("jax_enable_x64", not a.float32)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.stages import Stages
    from granular_jax.calibrate import least_squares, local_guess, local_term
    from granular_jax.dem.measure import bulk
    from granular_jax.dem.prepare import at_rest, pour
    from granular_jax.dem.batch import batch_sims, stack_members
    from granular_jax.dem.driver import advance, restart
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.steady import steady_measure
    from granular_jax.dem.system import Law, Units
    from granular_jax.params import Contact, Material
    from granular_jax.protocol import STOP_U_DEM, START_U_T, Protocol

    dtype_name = "float32" if a.float32 else "float64"
    dtype = jnp.float32 if a.float32 else jnp.float64
    mat, con = Material(), Contact()
    units = Units.of(mat)
    os.makedirs(os.path.join(a.out, "state"), exist_ok=True)
    done = {(float(r["stiffness_scale"]), r["dtype"], r["quantity"]) for r in read_rows(csv_path)}
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    kv("dtype", dtype_name)
    kv("geometry", f"h = {a.h:g} d, lx = {a.lx:g} d, packings = {a.packings}")
    kv("durations_s", f"pour <= {a.pour_s:g}, steady 24 deg {a.steady24_s:g} (from rest), steady 22 deg "
       f"{a.steady22_s:g} (from 24), windows the last half; ramps {a.rate:g} deg/s; settle <= {a.settle_s:g}")

    for scale in [float(s) for s in a.scales.split(",")]:
        tag = f"{scale:g}_{dtype_name}"
        if all((scale, dtype_name, q) in done for q in QUANTITIES):
            kv(f"skip_{tag}", "all rows present")
            continue
        law = Law.from_si(con, mat, 0.1, scale)
        b = a.packings
        def do_pour(_, cb):
            sims = [pour(a.h, a.lx, 1000 * k, law, units, pour_s=a.pour_s, dtype=dtype, log=lambda m: None)[0]
                    for k in range(b)]
            return batch_sims(sims), {"n_mobile": sims[0].chute.n_mobile}

        def steady(theta, dur):
            def fn(sim, cb):
                sim = restart(sim, stack_members([Protocol.constant(theta)] * b))
                sim, r = steady_measure(sim, dur, transient_fraction=0.5, on_chunk=cb)
                I, mu, mmt = [], [], []
                for pr in r["member_profiles"]:
                    bk = bulk(pr, 2.0, 0.3)
                    I += list(pr["I"][bk["mask"]])
                    mu += list(pr["mu"][bk["mask"]])
                    mmt.append(bk["mu"] - math.tan(math.radians(theta)))
                return sim, dict(u=[float(x) for x in r["u_top_m_s"]], steady=[bool(x) for x in r["steady"]],
                                 drift=[float(x) for x in r["drift"]], I=I, mu=mu, mu_minus_tan=mmt)
            return fn

        def ramp_fn(kind):
            def fn(sim, cb):
                if kind == "stop":
                    p = Protocol.stop(a.rate, STOP_U_DEM, 24.0)
                    span = 24.0
                else:
                    p = Protocol.start(a.rate, START_U_T, 8.0)
                    span = 90.0 - 8.0
                sim, r = ramp(restart(sim, stack_members([p] * b)), max_duration_s=span / a.rate, on_chunk=cb)
                return sim, dict(theta=[float(x) for x in r["theta_detect_deg"]],
                                 detected=[bool(x) for x in r["detected"]])
            return fn

        def do_settle(sim, cb):
            sim = advance(restart(sim, stack_members([Protocol.constant(8.0)] * b)), duration_s=a.settle_s,
                          on_chunk=cb, stop_when=at_rest(1e-4))
            return sim, {}

        tree = {"pour": (None, do_pour), "s24": ("pour", steady(24.0, a.steady24_s)),
                   "s22": ("s24", steady(22.0, a.steady22_s)), "stop": ("s24", ramp_fn("stop")),
                   "settle": ("stop", do_settle), "start": ("settle", ramp_fn("start"))}
        stages = Stages(os.path.join(a.out, "state"), tag, tree, kv, a.quiet,
                        {"pour": a.pour_s * b, "s24": a.steady24_s, "s22": a.steady22_s, "stop": 24.0 / a.rate,
                         "settle": a.settle_s, "start": 14.0 / a.rate + 0.2})

        def emit(q, value, members=(), **more):
            row = dict(stiffness_scale=scale, dtype=dtype_name, quantity=q, value=value, **more)
            ms = [float(x) for x in members]
            for i, x in enumerate(ms[:2]):
                row[f"m{i}"] = x
            if len(ms) > 1:
                row["std"] = float(np.std(ms, ddof=1))
            append_row(csv_path, row)
            kv(f"{q}_{tag}", f"{value:.5g}" + (f" (members {', '.join(f'{x:.5g}' for x in ms)})" if ms else ""))

        for q, st_name in (("u_top_24_m_s", "s24"), ("u_top_22_m_s", "s22")):
            if (scale, dtype_name, q) in done:
                continue
            _, info = stages[st_name]
            emit(q, float(np.mean(info["u"])), info["u"], steady=";".join(str(x) for x in info["steady"]),
                 drift=";".join(f"{x:.4f}" for x in info["drift"]),
                 mu_minus_tan=";".join(f"{x:.4f}" for x in info["mu_minus_tan"]), **stages.timing(st_name),
                 note=("steady" if all(info["steady"]) else "NOT steady (drift >= 5 %)"))
        for q, st_name, chain in (("theta_stop_deg", "stop", ("stop",)),
                                  ("theta_start_deg", "start", ("settle", "start"))):
            if (scale, dtype_name, q) in done:
                continue
            _, info = stages[st_name]
            th = np.asarray(info["theta"], float)
            emit(q, float(np.nanmean(th)), th, **stages.timing(*chain),
                 note="" if all(info["detected"]) else "not detected in every member")
        if not all((scale, dtype_name, q) in done for q in ("fit_mu_s", "fit_beta")):
            i1, i2 = stages["s24"][1], stages["s22"][1]
            I, mu = np.asarray(i1["I"] + i2["I"]), np.asarray(i1["mu"] + i2["mu"])
            t0, c0 = time.perf_counter(), time.process_time()
            fit = least_squares([local_term(I, mu)], local_guess(I, mu))
            tm = dict(wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0, simulated_s=0.0)
            note = f"{len(I)} bulk bins (22 and 24 deg, both packings)"
            for name in ("mu_s", "beta"):
                if (scale, dtype_name, f"fit_{name}") not in done:
                    emit(f"fit_{name}", fit.values[name], stderr=fit.stderr[name], note=note, **tm)
        tot = stages.timing("pour", "s24", "s22", "stop", "settle", "start")
        kv(f"total_{tag}", f"simulated {tot['simulated_s']:.2f} s, wall {tot['wall_s']:.0f} s, "
           f"cpu {tot['cpu_s']:.0f} s (2 packings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
