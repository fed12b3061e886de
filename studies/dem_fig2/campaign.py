"""The Fig. 2 DEM campaign: start and stop ramps of a thick layer (h = 110 d) without a
threshold, their u_top(t, theta) series and their velocity profiles at 20 deg.

    python studies/dem_fig2/campaign.py [--h 110] [--lx 40] [--packings 2] [--rates 10,1] [--out studies/dem_fig2]

Per thickness, ``--packings`` packings (seeds 0, 1000, ...) run as one vmapped batch, float32,
stiffness Table I / 100 (``Settings``), the stages:

1. ``pour``: random pour at theta = 0 until at rest (at most ``--pour-s``);
2. ``s24``: flow at 24 deg (the package's stop start, ``protocol.STOP_THETA0_DEG``), from the
   poured layer stretched in z by ``--dilate`` about the base surface and given eq 6's profile of
   this DEM's own calibration (``CALIBRATION``: each grain's downslope velocity at its height above
   the base); ``--initial rest``: from rest, which takes about 10 s more at h = 110 d (the continuum
   reaches 0.95 u_ss after 16 s). The stretch (default 5 %: the poured solid fraction, about 0.55,
   to about 0.52, the flowing one) matters: sheared at once, the jammed packing must dilate, and
   measured at h = 110 d it jumps at 1.1 m/s and grains leave the box after 0.085 s; stretched by
   5 %, the surface stays below 116 d over the first 0.06 s. Then it flows until every
   member is steady by the drift test *and* the momentum balance |dU/dt| / (g cos theta) < 0.005
   over the trailing ``--window`` (:func:`granular_jax.dem.steady.flow_until_balanced`), at most
   ``--preflow-s``;
3. ``stop_R``: per rate R, a stop ramp from that flow, 24 deg at -R deg/s, until the windowed
   u_top < u_stop = 7e-4 m/s (``protocol.STOP_U_DEM``) or theta = -THETA_LIMIT_DEG;
4. ``settle``: from the layer stopped by the first rate, at 8 deg until at rest (at most
   ``--settle-s``);
5. ``start_R``: per rate R, a start ramp from rest at ``--start-theta0`` (default 14 deg, below
   every DEM start detection: the fastest, 0.01 m/s at 1 deg/s, is 15.9 deg, studies/dem_fig4) at
   +R deg/s to ``--start-end`` (24 deg), the whole way (no threshold ends it).

Every ramp keeps its series averaged over ``--bin-s`` bins (t [s] from the ramp's start,
theta [deg], u_top [m/s] per member) and the coarse-grained profiles (1 d bins, the snapshot
after every chunk with |theta - 20| <= ``--band`` deg: per member z, phi, u) in its stage's
info. Every stage is resumable (:class:`granular_jax.dem.stages.Stages`, ``OUT/state``, a
mid-stage checkpoint every ``--checkpoint-s`` wall seconds), so a rerun of the same command
continues. After every stage ``OUT/series.csv`` and ``OUT/profiles.csv`` are rewritten from the
ramps done. Prints ``key: value`` lines.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
PROFILE_DEG = 20.0
CALIBRATION = dict(mu_s=0.2997, beta=0.726)  # studies/dem_calibration: the DEM's steady flows, eq 6


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", type=float, default=110.0, help="thickness [d]")
    ap.add_argument("--lx", type=float, default=40.0, help="period in x [d]")
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--rates", default="10,1", help="ramp rates [deg/s], run in this order")
    ap.add_argument("--pour-s", type=float, default=1.0)
    ap.add_argument("--preflow-s", type=float, default=40.0)
    ap.add_argument("--initial", choices=("eq6", "rest"), default="eq6",
                    help="s24 starts from eq 6's profile of CALIBRATION or from rest")
    ap.add_argument("--dilate", type=float, default=1.05, help="with --initial eq6: stretch the layer in z by this")
    ap.add_argument("--window", type=float, default=1.0, help="trailing window of both steadiness tests [s]")
    ap.add_argument("--steady-tol", type=float, default=0.05, help="max relative drift of u_top (the drift test)")
    ap.add_argument("--settle-s", type=float, default=2.0)
    ap.add_argument("--start-theta0", type=float, default=14.0, help="start ramps begin at rest here [deg]")
    ap.add_argument("--start-end", type=float, default=24.0, help="start ramps end here [deg]")
    ap.add_argument("--bin-s", type=float, default=0.005, help="the kept series' bin [s]")
    ap.add_argument("--band", type=float, default=0.25, help="profiles from snapshots within this of 20 deg [deg]")
    ap.add_argument("--checkpoint-s", type=float, default=900.0, help="wall seconds between mid-stage checkpoints")
    ap.add_argument("--out", default=HERE)
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


def binned(t, x, bin_s):
    """Means of the rows of x (n,) or (n, B) over bins of bin_s in t (n,): (t_bin (m,), x_bin)."""
    import numpy as np

    k = np.floor(t / bin_s + 1e-9).astype(int)
    keys, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
    x2 = x.reshape(len(t), -1)
    out = np.zeros((len(keys), x2.shape[1]))
    np.add.at(out, inv, x2)
    tb = np.zeros(len(keys))
    np.add.at(tb, inv, t)
    return tb / cnt, (out / cnt[:, None]).reshape((len(keys),) + x.shape[1:])


def main(argv=None) -> int:
    a = _args(argv)
    import jax

    jax.config.update("jax_enable_x64", False)
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.batch import batch_sims, stack_members
    from granular_jax.dem.driver import advance, restart
    from granular_jax.dem.measure import Z_BASE, add_sums, profile_sums_batch_jit, profiles
    from granular_jax.dem.prepare import at_rest, pour
    from granular_jax.dem.ramps import ramp
    from granular_jax.dem.series import series_si
    from granular_jax.dem.settings import Settings
    from granular_jax.dem.stages import Stages, resumable
    from granular_jax.dem.steady import flow_until_balanced, profile_edges
    from granular_jax.dem.system import Units
    from granular_jax.io import write_csv
    from granular_jax.params import Material, Rheology
    from granular_jax.rheology import steady_velocity
    from granular_jax.protocol import DETECT_WINDOW_S, START_U_T, STOP_THETA0_DEG, STOP_U_DEM, Protocol, \
        first_detection

    st = Settings(lx=a.lx, float32=True)
    units = Units.of(Material())
    law = st.law(Material())
    rates = [float(x) for x in a.rates.split(",")]
    b, h = a.packings, a.h
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    kv("setup", f"h = {h:g} d, lx = {a.lx:g} d, rates = {rates} deg/s, packings = {b}, stiffness / "
       f"{st.stiffness_scale:g}, float32, dt = {float(law.dt) * units.time:.3e} s")

    def do_pour(_, cb):
        sims = [pour(h, a.lx, 1000 * k, law, units, pour_s=a.pour_s, dtype=jnp.float32, on_chunk=cb,
                     log=lambda m: None)[0] for k in range(b)]
        return batch_sims(sims), {"n_mobile": int(sims[0].chute.n_mobile), "n": int(sims[0].chute.n)}

    @resumable
    def do_s24(sim, cb, resumed, carry):
        if not resumed:
            sim = restart(sim, stack_members([Protocol.constant(STOP_THETA0_DEG)] * b))
            if a.initial == "eq6":
                sim = sim.replace(state=eqx.tree_at(lambda s: (s.pos, s.vel), sim.state, eq6_start(sim)))
        sim, r = flow_until_balanced(sim, a.preflow_s, window_s=a.window, steady_tol=a.steady_tol, on_chunk=cb,
                                    carry=carry)
        if not np.all(r["steady_balance"]):
            raise SystemExit(f"s24: not steady by drift and momentum balance within --preflow-s {a.preflow_s:g} s "
                             f"(u_top {np.atleast_1d(r['u_top_m_s'])} m/s, dU/dt / (g cos) "
                             f"{np.atleast_1d(r['accel_over_g_cos'])}): rerun with a larger --preflow-s")
        return sim, dict(u=[float(x) for x in np.atleast_1d(r["u_top_m_s"])], flowed_s=float(r["flowed_s"]),
                         accel_over_g_cos=[float(x) for x in np.atleast_1d(r["accel_over_g_cos"])])

    def eq6_start(sim):
        """(pos, vel): the mobile grains' heights above Z_BASE stretched by --dilate, and eq 6's
        u(z - Z_BASE) of CALIBRATION (phi 0.52, the package's h) added downslope, in sqrt(g d); the
        base grains are left as they are (the tables are rebuilt at the next block)."""
        mobile = np.asarray(sim.chute.inv_mass) > 0
        pos = np.asarray(sim.state.pos).copy()
        pos[..., 1] = np.where(mobile, Z_BASE + (pos[..., 1] - Z_BASE) * a.dilate, pos[..., 1])
        z = pos[..., 1] - Z_BASE
        u = np.asarray(steady_velocity(np.clip(z, 0.0, h) * units.length, np.deg2rad(STOP_THETA0_DEG),
                                       h * units.length, Rheology(**CALIBRATION))) / units.velocity
        vel = np.asarray(sim.state.vel).copy()
        vel[..., 0] += np.where(mobile, u, 0.0)
        return jnp.asarray(pos, sim.state.pos.dtype), jnp.asarray(vel, sim.state.vel.dtype)

    def with_profile(cb, carry, edges):
        """on_chunk: add the chunk-end snapshot's profile sums to carry['sums'] within the band."""
        def f(s, ser):
            if abs(s.theta_deg() - PROFILE_DEG) <= a.band:
                snap = jax.device_get(profile_sums_batch_jit(s.state, s.chute, s.law, edges))
                carry["sums"] = add_sums(carry.get("sums"), snap)
                carry["n_snap"] = carry.get("n_snap", 0) + 1
            cb(s, ser)
        return f

    def ramp_info(sim, carry, edges, p):
        s = series_si(sim)
        t, th, u = s["t_s"][:, 0], s["theta_deg"][:, 0], s["u_top_m_s"]
        tb, ub = binned(t, u, a.bin_s)
        _, thb = binned(t, th, a.bin_s)
        first, _ = first_detection(p, t, u, DETECT_WINDOW_S)
        info = dict(t_s=tb, theta_deg=thb, u_top_m_s=ub, n_snap=int(carry.get("n_snap", 0)),
                    theta_detect_deg=[float(th[f]) if f >= 0 else float("nan") for f in first])
        if "sums" in carry:
            sums, lx = carry["sums"], float(np.asarray(sim.chute.lx).reshape(-1)[0])
            one = [profiles(jax.tree_util.tree_map(lambda x, i=i: x[i], sums), np.asarray(edges), lx,
                            np.deg2rad(PROFILE_DEG)) for i in range(b)]
            info["profiles"] = [{k: np.asarray(p[k]) for k in ("z", "phi", "u")} for p in one]
        return info

    def do_ramp(kind, rate):
        @resumable
        def fn(sim, cb, resumed, carry):
            edges = profile_edges(sim)
            if kind == "stop":
                p = stack_members([Protocol.stop(rate, STOP_U_DEM, STOP_THETA0_DEG)] * b)
                if not resumed:
                    sim = restart(sim, p)
                sim, _ = ramp(sim, window_s=st.window_s, max_duration_s=2 * STOP_THETA0_DEG / rate - sim.time_s,
                              on_chunk=with_profile(cb, carry, edges))
            else:
                p = stack_members([Protocol.start(rate, START_U_T, a.start_theta0)] * b)
                if not resumed:
                    sim = restart(sim, p)
                left = (a.start_end - a.start_theta0) / rate - sim.time_s
                if left > 0:
                    sim = advance(sim, duration_s=left, on_chunk=with_profile(cb, carry, edges))
            return sim, ramp_info(sim, carry, edges, p)
        return fn

    def do_settle(sim, cb):
        sim = restart(sim, stack_members([Protocol.constant(8.0)] * b))
        sim = advance(sim, duration_s=a.settle_s, on_chunk=cb, stop_when=at_rest(1e-4))
        return sim, dict(settled_s=float(sim.time_s))

    tree = {"pour": (None, do_pour), "s24": ("pour", do_s24), "settle": (f"stop_{rates[0]:g}", do_settle)}
    total = {"pour": a.pour_s, "s24": a.preflow_s, "settle": a.settle_s}
    for r in rates:
        tree[f"stop_{r:g}"] = ("s24", do_ramp("stop", r))
        tree[f"start_{r:g}"] = ("settle", do_ramp("start", r))
        total[f"stop_{r:g}"] = STOP_THETA0_DEG / r
        total[f"start_{r:g}"] = (a.start_end - a.start_theta0) / r
    sg = Stages(os.path.join(a.out, "state"), f"fig2_h{h:g}", tree, kv, a.quiet, total, checkpoint_s=a.checkpoint_s)

    def write_tables():
        ser, prof = [], []
        for r in rates:
            for kind in ("start", "stop"):
                name = f"{kind}_{r:g}"
                if not sg.done(name):
                    continue
                info = sg[name][1]
                for k in range(b):
                    ser += [dict(protocol=kind, rate_deg_s=r, packing=k, t_s=t, theta_deg=th, u_top_m_s=u[k])
                            for t, th, u in zip(info["t_s"], info["theta_deg"], info["u_top_m_s"])]
                    if "profiles" in info:
                        p = info["profiles"][k]
                        prof += [dict(protocol=kind, rate_deg_s=r, packing=k, theta_deg=PROFILE_DEG, z_over_d=z,
                                      phi=ph, u_m_s=u * units.velocity) for z, ph, u in zip(p["z"], p["phi"], p["u"])
                             if ph >= 1e-3]  # (the empty bins above the layer: no velocity)
        if ser:
            write_csv(os.path.join(a.out, "series.csv"), ser)
        if prof:
            write_csv(os.path.join(a.out, "profiles.csv"), prof)

    pre = sg["s24"][1]
    kv("s24", f"u_top {', '.join(f'{x:.3f}' for x in pre['u'])} m/s after {pre['flowed_s']:.2f} s, dU/dt / (g cos) "
       f"{', '.join(f'{x:+.5f}' for x in pre['accel_over_g_cos'])}")
    for r in rates:
        for kind in ("stop", "start"):
            name = f"{kind}_{r:g}"
            info = sg[name][1]
            th = np.asarray(info["theta_detect_deg"])
            kv(f"theta_{kind}_{r:g}", f"{', '.join(f'{x:.2f}' for x in th)} deg (u_t "
               f"{START_U_T if kind == 'start' else STOP_U_DEM:g} m/s), {info['n_snap']} snapshots at 20 deg, "
               f"theta at the end {info['theta_deg'][-1]:.2f} deg, cpu {info['cpu_s']:.0f} s")
            write_tables()
    t = sg.timing(*tree)
    kv("total", f"simulated {t['simulated_s']:.2f} s, cpu {t['cpu_s']:.0f} s ({b} packings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
