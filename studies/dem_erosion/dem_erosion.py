"""The laboratory protocol in both models (issue 11): DEM open chute against the continuum open chute.

    python studies/dem_erosion/dem_erosion.py --h 10,15 --rates 10,1 --packings 2 --length 100 --float32
    python studies/dem_erosion/dem_erosion.py --table      # the summary of OUT/erosion_dem.csv

Per thickness h: ``--packings`` open chutes (seeds 0, 1000, ...; ``dem prepare --open``: pour with
the gate closed, settle at 14.3 deg) as one vmapped batch at the default stiffness; per rate the
erosion run (:func:`granular_jax.dem.open_chute.erosion`: the gate opens, tilt, hold at detection
of the camera's windowed u_top >= u_t, until it falls to u_stop). Beside each, the continuum
open chute (:func:`granular_jax.continuum.erosion.erosion_run`) on the same chute length,
camera window, h_start, rate and thresholds, with Table II's rheology and the DEM's calibration
at / 100 (``--fit``, studies/dem_calibration: steady loss), for both outlets (``lip``: grains
fall off the end, as the DEM's open end; ``free``). Stage states are npz records in
``OUT/state/`` (resumable, :class:`granular_jax.dem.stages.Stages`).
Prints ``key: value`` lines; writes ``OUT/erosion_dem.csv`` (one row per packing and rate),
``OUT/dem_thresholds.csv`` (the angle at which each DEM run's windowed camera u_top first reached
each u_t of ``--continuum-ut``: the run is the same up to that sample, so this is the theta_start
that threshold detects) and ``OUT/compare.csv`` (the continuum beside the DEM means: the DEM's
theta_start at the row's u_t, its h_stop only at the u_t it held at).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import sys



def _mean_detected(v):
    """The mean of the members that detected (NaN, an empty cell, where none did)."""
    import numpy as np
    v = np.asarray(v, float)
    return float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h", default="10,15", help="h_start [d]")
    ap.add_argument("--rates", default="10,1", help="tilt rates [deg/s], run in this order")
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--length", type=float, default=100.0, help="chute length L [d]")
    ap.add_argument("--camera", type=float, default=0.5, help="camera centre as a fraction of L")
    ap.add_argument("--camera-width", type=float, default=0.2, help="camera width as a fraction of L")
    ap.add_argument("--ut", type=float, default=0.1, help="u_t [m/s]")
    ap.add_argument("--u-stop", type=float, default=0.005, help="u_stop [m/s]")
    ap.add_argument("--hold-s", type=float, default=4.0, help="the run goes on at most this after the ramp's "
                    "time to 30 deg [s]")
    ap.add_argument("--fit", default="0.3018,0.6919",
                    help="mu_s,beta of the DEM at / 100 (studies/dem_calibration, steady loss)")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--out", default="studies/dem_erosion")
    ap.add_argument("--continuum-ut", default=None, help="the continuum's thresholds u_t [m/s] beside the DEM's "
                    "(default: --ut only)")
    ap.add_argument("--done-only", action="store_true", help="no DEM runs: tables from the stages already done")
    ap.add_argument("--table", action="store_true")
    ap.add_argument("--figure", default=None, metavar="TAG",
                    help="draw OUT/TAG.png from OUT/series_TAG.npz (TAG e.g. open_L100_h10_100_float32_erosion_10)")
    ap.add_argument("--quiet", action="store_true")
    return ap.parse_args(argv)


SERIES = ("t_s", "theta_deg", "u_top_m_s", "h_cam_over_d", "u_x_m_s", "h_x_over_d", "phase", "n_active")


def figure(out: str, tag: str, member: int = 0) -> str:
    """OUT/<tag>.png from the series and result of one erosion stage: the DEM run's theta and
    camera u_top, u_s(x, t) (the paper's Fig. 5c) and the deposit (``dem plot``'s erosion figure)."""
    import matplotlib
    import numpy as np
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from granular_jax.dem.plot import _erosion_figure
    from granular_jax.dem.stages import read_stage_info
    from granular_jax.io import atomic_write
    from granular_jax.params import Material

    z = np.load(os.path.join(out, f"series_{tag}.npz"))
    res = read_stage_info(os.path.join(out, "state", f"{tag}.npz"))["result"]
    one = {k: (v[member] if isinstance(v, list) else v) for k, v in res.items()}
    pick = lambda a: a[:, member] if a.ndim >= 2 else a  # noqa: E731
    n = z["u_x_m_s"].shape[-1]
    xt = {"t_s": pick(z["t_s"])}
    for k in range(n):
        xt[f"u_x{k}_m_s"] = z["u_x_m_s"][:, member, k] if z["u_x_m_s"].ndim == 3 else z["u_x_m_s"][:, k]
        xt[f"h_x{k}_over_d"] = z["h_x_over_d"][:, member, k] if z["h_x_over_d"].ndim == 3 else z["h_x_over_d"][:, k]
    ts = {k: pick(z[k]) for k in ("t_s", "theta_deg", "u_top_m_s")}
    fig = _erosion_figure(plt, xt, ts, one, Material().d)
    fig.suptitle(f"{tag}, packing {member}")
    fig.tight_layout()
    path = os.path.join(out, f"{tag}.png")
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return path


def summary(path) -> str:
    import numpy as np

    with open(path) as f:
        rows = list(csv.DictReader(f))
    groups = {}
    for r in rows:
        groups.setdefault((float(r["h_start_over_d"]), float(r["rate_deg_s"])), []).append(r)
    out = ["| h_start/d | rate [deg/s] | theta_start [deg] | h_stop/d | removed / initial | motion began at x/L |",
           "|---|---|---|---|---|---|"]

    def ms(rs, k):
        v = np.array([float(r[k]) if r[k] not in ("", "None") else np.nan for r in rs])
        return f"{np.nanmean(v):.2f} +- {np.nanstd(v, ddof=1):.2f}" if np.isfinite(v).sum() > 1 else (
            f"{np.nanmean(v):.2f}" if np.isfinite(v).any() else "-")
    for (h, rate), rs in sorted(groups.items()):
        out.append(f"| {h:g} | {rate:g} | {ms(rs, 'theta_start_deg')} | {ms(rs, 'h_stop_over_d')} | "
                   f"{', '.join(r['n_removed'] + '/' + r['n_initial'] for r in rs)} | {ms(rs, 'onset_x_over_l')} |")
    return "\n".join(out)


def main(argv=None):
    a = _args(argv)
    if a.table:
        print(summary(os.path.join(a.out, "erosion_dem.csv")))
        return 0
    if a.figure:
        print(f"wrote {figure(a.out, a.figure)}")
        return 0
    import jax

    jax.config.update("jax_enable_x64", not a.float32)
    import jax.numpy as jnp
    import numpy as np

    from granular_jax.dem.stages import Stages, resumable
    from granular_jax.dem.open_chute import erosion, erosion_protocol, open_series_si, prepare_open
    from granular_jax.dem.batch import batch_sims, stack_members
    from granular_jax.dem.settings import Settings
    from granular_jax.dem.system import Units
    from granular_jax.io import write_csv
    from granular_jax.params import Material, Rheology

    st = Settings(float32=a.float32)
    dtype = jnp.float32 if a.float32 else jnp.float64
    mat = Material()
    units = Units.of(mat)
    law = st.law(mat)
    hs = [float(x) for x in a.h.split(",")]
    rates = [float(x) for x in a.rates.split(",")]
    b = a.packings
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    cam, win = a.camera * a.length, a.camera_width * a.length
    kv("setup", f"L = {a.length:g} d, camera {cam:g} d (width {win:g} d), h = {hs} d, rates = {rates} deg/s, "
       f"packings = {b}, u_t = {a.ut:g}, u_stop = {a.u_stop:g} m/s, stiffness / {st.stiffness_scale:g}, "
       f"{'float32' if a.float32 else 'float64'}")

    def do_fill(h):
        def fn(_, cb):
            sims = []
            for k in range(b):
                s, info = prepare_open(h, a.length, 1000 * k, law, units, pour_s=st.pour_s, settle_s=st.settle_s,
                                       dtype=dtype, on_chunk=cb, log=lambda m: None)
                sims.append(s.replace(open_end=s.open_end.with_camera(cam, win)))
            batch = batch_sims(sims)
            return batch, dict(n_mobile=info["n_mobile"], h_cam=[float(np.asarray(s.series["h_cam"][-1])[-1])
                                                                   for s in sims])
        return fn

    def do_erosion(rate, tag):
        @resumable
        def fn(sim, cb, resumed, carry):  # resumed: a mid-stage checkpoint of this run, with its series
            ramp = stack_members([erosion_protocol(rate, a.ut)] * b)
            sim, res = erosion(sim, ramp, a.u_stop, (30.0 - 14.3) / rate + a.hold_s, on_chunk=cb,
                               resume=dict(series=sim.series) if resumed else None)
            s = open_series_si(sim)  # the stage file keeps no series: the spatio-temporal record here
            np.savez_compressed(os.path.join(a.out, f"series_{tag}_erosion_{rate:g}.npz"),
                                **{k: np.asarray(s[k], np.float32) for k in SERIES})
            return sim, dict(result=res)
        return fn

    campaigns = {}
    for h in hs:
        tree = {"fill": (None, do_fill(h))}
        total = {"fill": (st.pour_s + st.settle_s) * b}
        tag = f"open_L{a.length:g}_h{h:g}_{st.stiffness_scale:g}_{'float32' if a.float32 else 'float64'}"
        for r in rates:
            tree[f"erosion_{r:g}"] = ("fill", do_erosion(r, tag))
            total[f"erosion_{r:g}"] = (30.0 - 14.3) / r + a.hold_s
        campaigns[h] = Stages(os.path.join(a.out, "state"), tag, tree, kv, a.quiet, total)

    from granular_jax.continuum.erosion import ChuteGeometry, chute_protocol, erosion_run

    mu_fit, beta_fit = (float(x) for x in a.fit.split(","))
    rheos = {"table2": Rheology(), "dem_fit": Rheology(mu_s=mu_fit, beta=beta_fit)}
    uts = [a.ut] if a.continuum_ut is None else [float(x) for x in a.continuum_ut.split(",")]
    from granular_jax.protocol import first_detection
    d = mat.d
    rows, comp, todo, first = [], [], [], []
    for r in rates:
        for h, sg in campaigns.items():
            name = f"erosion_{r:g}"
            if a.done_only and not sg.done(name):
                continue
            res = sg[name][1]["result"]
            for k in range(b):
                row = {key: res[key][k] for key in ("theta_start_deg", "theta_hold_deg", "t_start_s", "t_stop_s",
                                                     "h_start_over_d", "h_stop_over_d", "delta_h_over_d",
                                                     "n_initial", "n_removed", "onset_t_s")}
                row.update(h_start_nominal_over_d=h, rate_deg_s=r, packing=k, u_t_m_s=a.ut, u_stop_m_s=a.u_stop,
                           length_m=a.length * d, camera_m=cam * d, window_m=win * d,
                           onset_x_over_l=None if res["onset_x_m"][k] is None else res["onset_x_m"][k] / (a.length * d),
                           h_x_end_over_d=" ".join(f"{v:.2f}" for v in res["h_x_over_d"][k]),
                           cpu_s=sg[name][1]["cpu_s"])
                rows.append(row)
            th = np.array([np.nan if v is None else v for v in res["theta_start_deg"]], float)
            hst = np.array([np.nan if v is None else v for v in res["h_stop_over_d"]], float)
            kv(f"dem_h{h:g}_rate{r:g}", f"theta_start {np.nanmean(th):.2f} (members {th.round(2).tolist()}), "
               f"h_start {np.mean(res['h_start_over_d']):.2f} d, h_stop {np.nanmean(hst):.2f} d (members "
               f"{hst.round(2).tolist()}), removed {res['n_removed']} of {res['n_initial'][0]}, motion began at "
               f"x = {res['onset_x_m']} m")
            ser = np.load(os.path.join(a.out, f"series_{sg.tag}_erosion_{r:g}.npz"))
            th_at = {}
            for ut in uts:  # a threshold above the run's own: the run held at a.ut, its later record is not that
                hit, _ = first_detection(stack_members([erosion_protocol(r, ut)] * b), ser["t_s"][:, 0].astype(float),
                                         ser["u_top_m_s"].astype(float))
                th_at[ut] = np.where((hit >= 0) & (ut <= a.ut),
                                     ser["theta_deg"][np.maximum(hit, 0), np.arange(b)].astype(float), np.nan)
                first += [dict(h_start_nominal_over_d=h, rate_deg_s=r, packing=k, u_t_m_s=ut,
                               theta_first_deg=float(v)) for k, v in enumerate(th_at[ut])]
                kv(f"dem_first_h{h:g}_rate{r:g}_ut{ut:g}", f"theta {th_at[ut].round(2).tolist()} deg")
            todo.append((h, r, float(np.mean(res["h_start_over_d"])), th_at, hst))
            os.makedirs(a.out, exist_ok=True)
            write_csv(os.path.join(a.out, "erosion_dem.csv"), rows)
    # the continuum in float64 (the DEM ran in its own precision): after every DEM stage
    jax.config.update("jax_enable_x64", True)
    if first:
        write_csv(os.path.join(a.out, "dem_thresholds.csv"), first)
    for h, r, h0, th_at, hst in todo:
        for rname, rh in rheos.items():
            for outlet, ut in itertools.product(("lip", "free"), uts):
                geo = ChuteGeometry(length_m=a.length * d, camera_m=cam * d, window_m=win * d,
                                    n_cells=max(20, int(round(a.length / 2))), outlet=outlet)
                c = erosion_run(h0 * d, chute_protocol(r, ut), a.u_stop, rh, mat, geo)
                ct, ch = float(c.theta_start_deg), float(c.h_stop_over_d)
                kv(f"continuum_{rname}_{outlet}_ut{ut:g}_h{h:g}_rate{r:g}",
                   f"theta_start {ct:.2f}, h_stop {ch:.2f} d, drained "
                   f"{float(c.mass_out_over_d2) / float(c.mass_in_over_d2):.2f} of the mass")
                comp.append(dict(h_start_over_d=h0, rate_deg_s=r, rheology=rname, outlet=outlet, u_t_m_s=ut,
                                 drained_fraction=float(c.mass_out_over_d2) / float(c.mass_in_over_d2),
                                 mu_s=rh.mu_s, beta=rh.beta, theta_start_deg=ct, h_stop_over_d=ch,
                                 dem_theta_start_deg=_mean_detected(th_at[ut]),
                                 dem_detected=int(np.sum(np.isfinite(th_at[ut]))),
                                 dem_h_stop_over_d=_mean_detected(hst) if ut == a.ut else float("nan")))
    if comp:
        write_csv(os.path.join(a.out, "compare.csv"), comp)
    for h, sg in campaigns.items():
        t = sg.timing(*[n for n in sg.tree if sg.done(n)])
        kv(f"total_h{h:g}", f"simulated {t['simulated_s']:.2f} s, cpu {t['cpu_s']:.0f} s ({b} packings)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
