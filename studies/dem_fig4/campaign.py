"""The Fig. 4 DEM campaign: one 1 deg/s start ramp per packing, the four packings of a thickness
as one vmapped batch, every threshold's crossing read from the ramp's own series.

    python studies/dem_fig4/campaign.py --h 10,20,30,40 [--out studies/dem_fig4]

Per thickness h the packings ``packings/h{h}_p{0..3}.npz`` (float32, stiffness / 100, the
Fig. 3 campaign's settled layers) are batched (:func:`granular_jax.dem.batch.batch_sims`) and
ramped from rest at 8 deg at +1 deg/s until every member's windowed u_top passes the largest
threshold (0.2 m/s). The crossings of every threshold u_t = 0.01 ... 0.2 m/s are found on the
series with the DEM runs' detection (:func:`granular_jax.protocol.first_detection`, u_top
averaged over the trailing ``DETECT_WINDOW_S``) before the series is dropped.

The ramp is a resumable stage (:class:`granular_jax.dem.stages.Stages`): a mid-ramp checkpoint
``OUT/state/fig4_h{h}_ramp.part.npz`` every ``--checkpoint-s`` wall seconds, so a rerun of the
same command continues an interrupted ramp where it stopped. After each thickness,
``OUT/crossings.csv`` (one row per packing and threshold, with the ramp's CPU seconds) is
rewritten from every finished stage. Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
U_TS = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2)
RATE_DEG_S, THETA0_DEG = 1.0, 8.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", default="10,20,30,40", help="thicknesses [d], run in this order")
    ap.add_argument("--packings", type=int, default=4, help="packings per thickness (packings/h{h}_p{k}.npz)")
    ap.add_argument("--out", default=HERE)
    ap.add_argument("--checkpoint-s", type=float, default=600.0, help="wall seconds between mid-ramp checkpoints")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", False)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.batch import batch_sims, stack_members
    from granular_jax.dem.driver import restart
    from granular_jax.dem.files import load_sim
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.series import series_si
    from granular_jax.dem.stages import Stages, read_stage_info, resumable
    from granular_jax.io import write_csv
    from granular_jax.protocol import DETECT_WINDOW_S, Protocol, first_detection

    hs = [float(x) for x in a.h.split(",")]
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    files = lambda h: [os.path.join(HERE, "packings", f"h{h:g}_p{k}.npz") for k in range(a.packings)]  # noqa: E731

    def load(h):
        def fn(_, cb):
            sims = [load_sim(p, dtype=jnp.float32)[0] for p in files(h)]
            return batch_sims(sims), dict(n_mobile=int(sims[0].chute.n_mobile), packings=files(h))
        return fn

    @resumable
    def do_ramp(sim, cb, resumed, carry):
        b = int(np.asarray(sim.state.step).shape[0])
        if not resumed:  # else: the mid-ramp checkpoint's sim and series
            sim = restart(sim, stack_members([Protocol.start(RATE_DEG_S, max(U_TS), THETA0_DEG)] * b))
        sim, r = ramp(sim, window_s=DETECT_WINDOW_S, max_duration_s=(90.0 - THETA0_DEG) / RATE_DEG_S - sim.time_s,
                      on_chunk=cb)
        s = series_si(sim)
        t, th = s["t_s"][:, 0], s["theta_deg"]
        theta = {}
        for u_t in U_TS:
            first, _ = first_detection(stack_members([Protocol.start(RATE_DEG_S, u_t, THETA0_DEG)] * b), t,
                                       s["u_top_m_s"], DETECT_WINDOW_S)
            theta[f"{u_t:g}"] = [float(th[f, k]) if f >= 0 else float("nan") for k, f in enumerate(first)]
        return sim, dict(theta=theta, detected=[bool(x) for x in r["detected"]], simulated_ramp_s=float(t[-1]))

    state = os.path.join(a.out, "state")
    stages = {h: Stages(state, f"fig4_h{h:g}", {"load": (None, load(h)), "ramp": ("load", do_ramp)}, kv, a.quiet,
                        {"ramp": 16.0}, checkpoint_s=a.checkpoint_s) for h in hs}

    def write_table():
        rows = dict(h_over_d=[], packing=[], u_t_m_s=[], theta_deg=[], rate_deg_s=[], theta0_deg=[], cpu_s=[])
        for h in (10.0, 20.0, 30.0, 40.0):
            p = os.path.join(state, f"fig4_h{h:g}_ramp.npz")
            if not os.path.isfile(p):
                continue
            info = read_stage_info(p)
            for u_t in U_TS:
                for k, th in enumerate(info["theta"][f"{u_t:g}"]):
                    for key, v in zip(rows, (h, k, u_t, th, RATE_DEG_S, THETA0_DEG, info["cpu_s"])):
                        rows[key].append(v)
        if rows["h_over_d"]:
            write_csv(os.path.join(a.out, "crossings.csv"), rows)

    for h, sg in stages.items():
        info = sg["ramp"][1]
        for u_t in U_TS:
            th = np.array(info["theta"][f"{u_t:g}"])
            kv(f"theta_start_h{h:g}_ut{u_t:g}", f"{np.nanmean(th):.2f} +- {np.nanstd(th, ddof=1):.2f} deg "
               f"({', '.join(f'{x:.2f}' for x in th)})")
        write_table()
    return 0


if __name__ == "__main__":
    sys.exit(main())
