"""DEM start and stop angles at the paper's rates for Fig. 3 (issue 10, section 5): ``studies/dem_fig3/``.

    python studies/dem_fig3/dem_fig3.py --h 10,20,30,40 --rates 10 --packings 4 --lx 40 --float32
    python studies/dem_fig3/dem_fig3.py --table          # mean +- std per (protocol, h, rate) of angles.csv

Per thickness h, ``--packings`` packings (seeds 0, 1000, ...) run as one vmapped batch at the
default stiffness (``Settings.stiffness_scale``), the paper's protocol (Section II.B):

1. ``pour``: random pour at theta = 0 until at rest (at most --pour-s);
2. ``s24``: flow at 24 deg until steady (:func:`granular_jax.dem.steady.flow_until_steady`, the
   steadiness test of steady runs over a trailing ``Settings.steady_window_s``, at most
   --preflow-s; NotSteadyError past it);
3. ``stop_R``: per rate R, a stop ramp from that steady flow: 24 deg, -R deg/s, detected when
   the windowed u_top < u_stop = 7e-4 m/s (``protocol.STOP_U_DEM``);
4. ``settle``: from the layer stopped by the first rate's ramp, at 8 deg until every member's
   rms and surface velocities are below 1e-4 m/s (at most --settle-s);
5. ``start_R``: per rate R, a start ramp from rest at 8 deg, +R deg/s, detected when the
   windowed u_top > u_t = 0.1 m/s.

Every stage's end state is an npz record in ``OUT/state/`` so the campaign
resumes at its first missing stage, in this or a later session (:class:`granular_jax.dem.stages.Stages`);
``OUT/angles.csv`` (:data:`granular_jax.tables.ANGLES`: one row per packing and detected
ramp, with ``ramp_start_u_top_m_s``, ``preflow_s_used``, ``cpu_s`` of the ramp stage) is
rewritten from the stages done after every stage, so ``granular-jax compare --dem-angles
OUT/angles.csv`` reads it at any time. Prints ``key: value`` lines; progress in simulated
seconds per stage on stderr.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import os
import sys



def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", default="10,20,30,40", help="thicknesses [d], run in this order")
    ap.add_argument("--rates", default="10", help="ramp rates [deg/s], run in this order")
    ap.add_argument("--packings", type=int, default=4)
    ap.add_argument("--lx", type=float, default=40.0)
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--stiffness-scale", type=float, default=None, help="default: Settings.stiffness_scale")
    ap.add_argument("--pour-s", type=float, default=0.4)
    ap.add_argument("--preflow-s", type=float, default=15.0)
    ap.add_argument("--settle-s", type=float, default=2.0)
    ap.add_argument("--out", default="studies/dem_fig3")
    ap.add_argument("--until-s24", action="store_true", help="run the pour and s24 stages only (the start "
                    "state of a steady ladder: studies/dem_calibration/dem_calibration.py --from-state OUT/state)")
    ap.add_argument("--table", action="store_true", help="print the summary of OUT/angles.csv and exit")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def summary(path) -> str:
    """Markdown: mean +- sample std over packings per (protocol, h, rate)."""
    import numpy as np

    with open(path) as f:
        rows = list(csv.DictReader(f))
    groups = {}
    for r in rows:
        groups.setdefault((r["protocol"], float(r["h_over_d"]), float(r["rate_deg_s"])), []).append(r)
    lines = ["| protocol | h/d | rate [deg/s] | theta [deg] (mean +- std) | members | u_top at ramp start [m/s] | "
             "CPU [s] |", "|---|---|---|---|---|---|---|"]
    for (p, h, rate), rs in sorted(groups.items()):
        th = np.array([float(r["theta_deg"]) for r in rs])
        u0 = np.array([float(r["ramp_start_u_top_m_s"] or "nan") for r in rs])
        sd = f" +- {np.std(th, ddof=1):.2f}" if len(th) > 1 else ""
        u = f"{np.nanmean(u0):.3f}" if np.isfinite(u0).any() else "-"
        lines.append(f"| {p} | {h:g} | {rate:g} | {th.mean():.2f}{sd} | {', '.join(f'{x:.2f}' for x in th)} | {u} | "
                     f"{float(rs[0]['cpu_s']):.0f} |")
    return "\n".join(lines)


def main(argv=None):
    a = _args(argv)
    csv_path = os.path.join(a.out, "angles.csv")
    if a.table:
        print(summary(csv_path))
        return 0
    import jax

    jax.config.update("jax_enable_x64", not a.float32)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.stages import Stages, resumable
    from granular_jax.dem.prepare import at_rest, pour
    from granular_jax.dem.batch import batch_sims, stack_members
    from granular_jax.dem.driver import advance, restart
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.series import series_si
    from granular_jax.dem.steady import flow_until_steady
    from granular_jax.dem.settings import Settings
    from granular_jax.dem.system import Units
    from granular_jax.params import Material
    from granular_jax.protocol import STOP_U_DEM, START_U_T, Protocol
    from granular_jax.tables import write_angles

    st = Settings(lx=a.lx, float32=a.float32, **({} if a.stiffness_scale is None else
                                                       dict(stiffness_scale=a.stiffness_scale)))
    dtype = jnp.float32 if a.float32 else jnp.float64
    dtype_name = "float32" if a.float32 else "float64"
    mat = Material()
    units = Units.of(mat)
    law = st.law(mat)
    hs = [float(x) for x in a.h.split(",")]
    rates = [float(x) for x in a.rates.split(",")]
    b = a.packings
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    kv("setup", f"lx = {a.lx:g} d, h = {hs} d, rates = {rates} deg/s, packings = {b}, stiffness / "
       f"{st.stiffness_scale:g}, {dtype_name}, dt = {float(law.dt) * units.time:.3e} s")

    def do_pour(h):
        def fn(_, cb):
            sims = [pour(h, a.lx, 1000 * k, law, units, pour_s=a.pour_s, dtype=dtype, on_chunk=cb,
                         log=lambda m: None)[0]
                    for k in range(b)]
            return batch_sims(sims), {"n_mobile": int(sims[0].chute.n_mobile), "n": int(sims[0].chute.n)}
        return fn

    @resumable
    def do_s24(sim, cb, resumed, carry):  # resumed: a mid-stage checkpoint (the steadiness test reads its series)
        if not resumed:
            sim = restart(sim, stack_members([Protocol.constant(24.0)] * b))
        sim, r = flow_until_steady(sim, a.preflow_s, window_s=st.steady_window_s, steady_tol=st.steady_tol,
                                   u_flow=st.u_flow, on_chunk=cb, what="the pre-flow")
        return sim, dict(u=[float(x) for x in np.atleast_1d(r["u_top_m_s"])], flowed_s=float(r["flowed_s"]),
                         drift=[float(x) for x in np.atleast_1d(r["drift"])])

    def do_ramp(kind, rate):
        @resumable
        def fn(sim, cb, resumed, carry):
            if kind == "stop":
                p, span = Protocol.stop(rate, STOP_U_DEM, 24.0), 24.0
            else:
                p, span = Protocol.start(rate, START_U_T, 8.0), 90.0 - 8.0
            if not resumed:  # else: a mid-stage checkpoint of this ramp (t = its time since the start)
                sim = restart(sim, stack_members([p] * b))
            sim, r = ramp(sim, window_s=st.window_s, max_duration_s=span / rate - sim.time_s, on_chunk=cb)
            return sim, dict(theta=[float(x) for x in r["theta_detect_deg"]],
                             detected=[bool(x) for x in r["detected"]])
        return fn

    def do_settle(sim, cb):
        sim = restart(sim, stack_members([Protocol.constant(8.0)] * b))
        m_tot = np.sum(np.asarray(sim.chute.mass)[:, sim.chute.n_base:], axis=1) * units.mass
        sim = advance(sim, duration_s=a.settle_s, on_chunk=cb, stop_when=at_rest(1e-4))
        ser = series_si(sim)
        v_rms = np.sqrt(2 * ser["ke_j"][-sim.blocks_per_chunk:].max(axis=0) / m_tot)
        return sim, dict(v_rms_m_s=[float(x) for x in v_rms])

    campaigns = {}
    for h in hs:
        tree = {"pour": (None, do_pour(h)), "s24": ("pour", do_s24), "settle": (f"stop_{rates[0]:g}", do_settle)}
        total = {"pour": a.pour_s * b, "s24": a.preflow_s, "settle": a.settle_s}
        for r in rates:
            tree[f"stop_{r:g}"] = ("s24", do_ramp("stop", r))
            tree[f"start_{r:g}"] = ("settle", do_ramp("start", r))
            total[f"stop_{r:g}"] = 24.0 / r
            total[f"start_{r:g}"] = 14.0 / r + 0.2  # to about 22 deg
        tag = f"h{h:g}_{st.stiffness_scale:g}_{dtype_name}"
        campaigns[h] = Stages(os.path.join(a.out, "state"), tag, tree, kv, a.quiet, total)

    def write_table():
        """angles.csv from every ramp stage done so far; rows of other (h, rate) pairs already there are kept."""
        rows = []
        for h, sg in campaigns.items():
            for r in rates:
                for kind in ("stop", "start"):
                    name = f"{kind}_{r:g}"
                    if not sg.done(name):
                        continue
                    info = sg[name][1]
                    pre = sg["s24"][1]
                    for k, (th, ok) in enumerate(zip(info["theta"], info["detected"])):
                        if not ok:
                            kv(f"not_detected_h{h:g}_{name}", f"packing {k}")
                            continue
                        rows.append(dict(protocol=kind, h_over_d=h, d_m=units.length, rate_deg_s=r,
                                         u_t_m_s=START_U_T if kind == "start" else STOP_U_DEM, theta_deg=th,
                                         packing=k, theta0_deg=8.0 if kind == "start" else 24.0,
                                         ramp_start_u_top_m_s=pre["u"][k] if kind == "stop" else math.nan,
                                         preflow_s_used=pre["flowed_s"] if kind == "stop" else math.nan,
                                         lx_over_d=a.lx, stiffness_scale=st.stiffness_scale,
                                         cpu_s=info["cpu_s"] + (sg["settle"][1]["cpu_s"] if kind == "start" else 0)))
        if os.path.isfile(csv_path):  # keep the rows of thicknesses and rates this call does not run
            ran = set(itertools.product(hs, rates))
            with open(csv_path) as f:
                kept = [r for r in csv.DictReader(f) if (float(r["h_over_d"]), float(r["rate_deg_s"])) not in ran]
            rows = kept + rows
        if rows:
            write_angles(csv_path, rows)

    if a.until_s24:
        for h, sg in campaigns.items():
            info = sg["s24"][1]
            kv(f"s24_h{h:g}", f"u_top {', '.join(f'{x:.4f}' for x in info['u'])} m/s after {info['flowed_s']:.2f} s, "
               f"cpu {sg.timing('pour', 's24')['cpu_s']:.0f} s")
        return 0
    for r in rates:
        for h, sg in campaigns.items():
            for kind in ("stop", "start"):
                name = f"{kind}_{r:g}"
                th = np.asarray(sg[name][1]["theta"], float)
                kv(f"theta_{name}_h{h:g}", f"{np.nanmean(th):.3f} +- {np.nanstd(th, ddof=1) if b > 1 else 0:.3f} "
                   f"(members {', '.join(f'{x:.3f}' for x in th)})")
                write_table()
    tot = {h: sg.timing(*[n for n in sg.tree if sg.done(n)]) for h, sg in campaigns.items()}
    for h, t in tot.items():
        kv(f"total_h{h:g}", f"simulated {t['simulated_s']:.2f} s, cpu {t['cpu_s']:.0f} s ({b} packings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
