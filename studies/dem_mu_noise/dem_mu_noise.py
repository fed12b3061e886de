"""How well one steady DEM run resolves the momentum balance: the bulk mean mu - tan(theta)
against the layer's dU/dt / (g cos theta), per window length. Prints `key: value` lines.

    python studies/dem_mu_noise/dem_mu_noise.py [--h 10] [--duration 4] [--packings 2] [--state studies/dem_fig3/state]

From the steady flow at 24 deg of the Fig. 3 campaign (its s24 stage, float32, / 100, L_x = 40 d)
it flows on at 24 deg for ``--duration`` s, takes the profile sums after every chunk, and for
windows of 0.25, 0.5, 1 and 2 s prints the spread (standard deviation over windows and members)
of the bulk mu - tan(theta) and of dU/dt / (g cos theta) (U: the layer's mass-weighted mean
downslope velocity, least-squares slope). Both are 0 in steady uniform flow; the spread is what
one run of that length can resolve (granular_jax.dem.steady.flow_until_balanced tests the second).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--h", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--state", default="studies/dem_fig3/state")
    a = ap.parse_args(argv)
    import jax
    import numpy as np

    from granular_jax.dem.stages import read_stage
    from granular_jax.dem.measure import accel_over_g_cos, add_sums, bulk, mean_velocity, profile_sums_batch_jit
    from granular_jax.dem.batch import batch_sims, member, stack_members
    from granular_jax.dem.driver import advance, restart
    from granular_jax.dem.steady import profile_edges, window_profiles
    from granular_jax.protocol import Protocol

    src = os.path.join(a.state, f"h{a.h:g}_100_float32_s24.npz")
    if not os.path.isfile(src):
        raise SystemExit(f"state: {src} is missing (run studies/dem_fig3/dem_fig3.py --h {a.h:g} --float32 first)")
    full = read_stage(src)[0]
    sim = batch_sims([member(full, k) for k in range(a.packings)])
    sim = restart(sim, stack_members([Protocol.constant(24.0)] * a.packings))
    edges = profile_edges(sim, 1.0)
    snaps = []
    sim = advance(sim, duration_s=a.duration, on_chunk=lambda s, ser: snaps.append(
        (s.time_s, jax.device_get(profile_sums_batch_jit(s.state, s.chute, s.law, edges)))))
    theta = np.deg2rad(24.0)
    t = np.array([x[0] for x in snaps])
    u = np.array([mean_velocity(x) for _, x in snaps])
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    kv("setup", f"h = {a.h:g} d, {a.packings} packings, {a.duration:g} s at 24 deg, {len(t)} chunks of "
       f"{np.median(np.diff(t)):.4f} s")
    for w in (0.25, 0.5, 1.0, 2.0):
        mm, acc = [], []
        for k in range(int(round(a.duration / w))):
            sel = (t > k * w) & (t <= (k + 1) * w)
            if sel.sum() < 3:
                continue
            pr = window_profiles(sim, functools.reduce(add_sums, [x for (_, x), s in zip(snaps, sel) if s]), edges)
            mm.append([bulk(p)["mu"] - np.tan(theta) for p in pr["member_profiles"]])
            acc.append(accel_over_g_cos(t[sel] / sim.units.time, u[sel], theta))
        if len(mm) < 2:  # no spread from fewer than two windows
            continue
        mm, acc = np.array(mm), np.array(acc)
        kv(f"window_{w:g}s", f"{len(mm)} windows: bulk mu - tan mean {mm.mean():+.4f}, spread {mm.std(ddof=1):.4f}; "
           f"dU/dt/(g cos) mean {acc.mean():+.5f}, spread {acc.std(ddof=1):.5f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
