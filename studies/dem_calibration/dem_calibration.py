"""The DEM calibration at the default stiffness (issue 10, section 3): steady flow curves by the
momentum balance -> mu_s, beta (local and steady losses) per thickness and for all together.
Prints `key: value` lines; writes OUT/runs.csv, local.csv, flowcurve.nc (all runs), the two
calibrations (OUT/cal_local, OUT/cal_steady: ``granular-jax calibrate`` on the runs steady by
both tests, ``steady_balance``) and OUT/fits.csv (one fit per thickness and the miss of the
common fit at each).

    python studies/dem_calibration/dem_calibration.py --out studies/dem_calibration --h 10,20 --packings 2 \
        --lx 40 --float32
    python studies/dem_calibration/dem_calibration.py --out studies/dem_calibration --tables   # tables and fits only
    python studies/dem_calibration/dem_calibration.py --tables --out studies/dem_calibration/combined \
        --stages studies/dem_calibration:10,20 studies/dem_calibration/window1:30,40   # ladders of two campaigns

Per thickness h the ladder starts from the steady flow at 24 deg of the Fig. 3 campaign
(``--from-state``, default studies/dem_fig3/state: its ``s24`` stage, the first ``--packings`` of
its four packings; run ``studies/dem_fig3/dem_fig3.py --h H`` first if it is missing), then runs 24,
25 (from 24), 23 (from 24), 22, 21, 20 deg (each from the one above): every angle flows until
every member is steady by the drift test *and* the layer's momentum balance, |dU/dt| / (g cos
theta) < 0.005, both over the trailing ``--window`` (:func:`granular_jax.dem.steady.flow_until_balanced`,
which says why the bulk |mu - tan theta| is reported with its standard error rather than tested),
at most ``--max-s``; then it is measured over ``--measure``. A run not steady by then stays in
runs.csv (``steady_balance`` false) and is left out of the calibrations. Stages are resumable
(npz records in OUT/state), like dem_fig3.py, an angle cut off mid-way from its last
checkpoint (every 15 min of wall time, OUT/state/*.part.npz, with the window's snapshots).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import subprocess
import sys


KEEP = ("u_top_m_s", "u_top_std_m_s", "u_late_m_s", "drift", "drift_prev", "flowing", "steady", "mu_minus_tan",
        "mu_minus_tan_se", "accel_over_g_cos", "steady_balance", "window_s", "flowed_s", "passed_s", "member_profiles")
TABLE_II = dict(mu_s=0.274, beta=0.93)


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="studies/dem_calibration")
    ap.add_argument("--h", default="10,20,30,40", help="thicknesses [d]")
    ap.add_argument("--angles", default="24,25,23,22,21,20", help="ladder order [deg] (24 first: the start state)")
    ap.add_argument("--packings", type=int, default=2)
    ap.add_argument("--lx", type=float, default=40.0)
    ap.add_argument("--stiffness-scale", type=float, default=None, help="default: Settings' (the DEM default)")
    ap.add_argument("--window", type=float, default=0.5, help="trailing window of both steadiness tests [s]")
    ap.add_argument("--max-s", type=float, default=6.0, help="each angle flows until steady, at most this [s]")
    ap.add_argument("--measure", type=float, default=1.0, help="then the measurement window [s]")
    ap.add_argument("--from-state", default="studies/dem_fig3/state", help="state dir of the Fig. 3 campaign (s24)")
    ap.add_argument("--float32", action="store_true")
    ap.add_argument("--tables", action="store_true", help="only assemble the tables and fits from OUT/state")
    ap.add_argument("--stages", nargs="+", metavar="DIR:H[,H]", default=None,
                    help="with --tables: assemble from these campaigns' DIR/state instead, each for the thicknesses "
                         "given (their settings.json must agree but for the steadiness window)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.packings < 1 or a.packings > 4:
        ap.error(f"packings must be in [1, 4] (the Fig. 3 campaign has 4), got {a.packings}")
    for k in ("window", "max_s", "lx", "measure"):
        if not getattr(a, k) > 0:
            ap.error(f"{k.replace('_', '-')} must be > 0, got {getattr(a, k)}")
    if a.stages is not None:
        if not a.tables:
            ap.error("stages: only with --tables (a campaign runs into OUT/state)")
        src = []
        for x in a.stages:
            d, _, hs = x.rpartition(":")
            try:
                hs = sorted({float(h) for h in hs.split(",")})
            except ValueError:
                hs = []
            if not d or not hs:
                ap.error(f"stages: {x!r} must be DIR:H[,H] (thicknesses in d)")
            if not os.path.isfile(os.path.join(d, "settings.json")):
                ap.error(f"stages: {d}/settings.json is missing (not a campaign's OUT)")
            src.append((d, hs))
        every = [h for _, hs in src for h in hs]
        if len(every) != len(set(every)):
            ap.error(f"stages: a thickness is given twice ({every})")
        a.stages = src
    if a.max_s < 2 * a.window:
        ap.error(f"max-s must be >= 2 x window ({2 * a.window:g} s), got {a.max_s:g}")
    return a


def parents(angles):
    """{angle: parent stage name}: the angle already run nearest to it on its side of 24 deg,
    else the start state s24."""
    out = {}
    for i, a in enumerate(angles):
        lo, hi = min(24.0, a), max(24.0, a)
        done = [x for x in angles[:i] if lo <= x <= hi]
        out[a] = f"a{min(done, key=lambda x: abs(x - a)):g}" if done else "s24"
    return out


def assemble(sources, units):
    """Every angle stage saved in each source's state dir -> runs and local rows (sorted by h,
    then angle descending), numbered in that order. sources: [(state dir, thicknesses or None
    for all, the Settings it ran with)] (run rows carry that Settings' ``steady_window_s``)."""
    from granular_jax.dem.flowcurve import run_rows
    from granular_jax.dem.stages import read_stage_info

    found = []
    for state, hs, st in sources:
        for p in glob.glob(os.path.join(state, "h*_a*.npz")):
            m = re.match(r"h([\d.]+)_([\de.+]+)_(float\d+)_a([\d.]+)\.npz$", os.path.basename(p))
            if m and (hs is None or float(m.group(1)) in hs):
                found.append((float(m.group(1)), float(m.group(4)), p, st))
    runs, local = [], []
    for h, a, p, st in sorted(found, key=lambda x: (x[0], -x[1])):
        info = read_stage_info(p)
        r, lo = run_rows(info["res"], a, h, info["res"]["flowed_s"], info["wall_s"], st, units, first_run=len(runs))
        runs += r
        local += lo
    return runs, local


def stage_sources(stages):
    """[(DIR, thicknesses)] of --stages -> assemble's sources (raises SystemExit naming the
    setting where two campaigns differ in more than the steadiness window)."""
    import json

    from granular_jax.dem.settings import Settings

    out, first = [], None
    for d, hs in stages:
        with open(os.path.join(d, "settings.json")) as f:
            cfg = json.load(f)
        if first is None:
            first = cfg
        diff = [k for k in cfg.keys() | first.keys() if k != "steady_window_s" and cfg.get(k) != first.get(k)]
        if diff:
            raise SystemExit(f"stages: {d}/settings.json differs from {stages[0][0]}'s in {sorted(diff)}: "
                             "their runs are not one calibration's")
        out.append((os.path.join(d, "state"), hs, Settings(**cfg)))
    return out


def fits(out, kv):
    """Per thickness, one (mu_s, beta) fit with each loss (local: the bulk bins; steady: u_top,
    eq 6) on the tables the common calibrations read (OUT/runs_steady_balance.csv,
    local_steady_balance.csv), and the miss of the common steady fit (OUT/cal_steady) there;
    the row ``all`` is the common fits of OUT/cal_local and OUT/cal_steady."""
    import json

    import numpy as np

    from granular_jax import tables
    from granular_jax.calibrate import calibrate, steady_model
    from granular_jax.params import Material

    mat = Material()
    runs = tables.read_runs(os.path.join(out, "runs_steady_balance.csv"))
    local = tables.read_local(os.path.join(out, "local_steady_balance.csv"))
    sd = tables.steady_data(runs, mat.d, mat.phi)
    h_run = runs["h_over_d"][sd["rows"]]
    h_bin = np.array([runs["h_over_d"][np.flatnonzero(runs["run"] == r)[0]] for r in local["run"]])
    common = {}
    for loss in ("local", "steady"):
        with open(os.path.join(out, f"cal_{loss}", "calibration.json")) as f:
            common[loss] = json.load(f)
    rows = []
    for h in sorted(set(h_run)) + ["all"]:
        sel = np.ones_like(h_run, bool) if h == "all" else h_run == h
        bins = local["valid"] & (True if h == "all" else h_bin == h)
        row = dict(h_over_d=h, runs_steady=int(sel.sum()), bulk_bins=int(bins.sum()))
        for loss in ("local", "steady"):
            if h == "all":
                v, e = common[loss], {k: common[loss][f"{k}_stderr"] for k in ("mu_s", "beta")}
            elif (sel.sum() if loss == "steady" else bins.sum()) >= 2:
                data = ({k: v[sel] for k, v in sd.items() if k != "rows"} if loss == "steady"
                        else dict(I=local["I"][bins], mu=local["mu"][bins]))
                fr = calibrate(**{loss: data}, material=mat)
                v, e = fr.values, fr.stderr
            else:
                continue
            row.update({f"{loss}_mu_s": v["mu_s"], f"{loss}_mu_s_se": e["mu_s"], f"{loss}_beta": v["beta"],
                        f"{loss}_beta_se": e["beta"]})
        if h != "all":
            pred = np.asarray(steady_model(common["steady"], np.deg2rad(sd["angle_deg"][sel]), sd["h_m"][sel],
                                           sd["d_m"][sel], sd["phi"][sel]))
            miss = pred / sd["u_top_m_s"][sel] - 1
            row.update(common_fit_u_miss_rms=float(np.sqrt(np.mean(miss**2))),
                       common_fit_u_miss_mean=float(miss.mean()))
        rows.append(row)
        kv(f"fit_h{h}", ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                                  if k != "h_over_d"))
    return rows


def main(argv=None):
    a = _args(argv)
    import jax

    jax.config.update("jax_enable_x64", not a.float32)
    import dataclasses

    import numpy as np

    from granular_jax.dem.stages import Stages, read_stage, resumable
    from granular_jax.dem.flowcurve import steady_at, write_tables
    from granular_jax.dem.batch import batch_sims, member
    from granular_jax.dem.settings import Settings
    from granular_jax.dem.system import Units
    from granular_jax.io import write_csv, write_json
    from granular_jax.params import Material

    st = Settings(lx=a.lx, float32=a.float32, packings=a.packings, until_steady_s=a.max_s, steady_window_s=a.window,
                  **({} if a.stiffness_scale is None else dict(stiffness_scale=a.stiffness_scale)))
    units = Units.of(Material())
    dtype_name = "float32" if a.float32 else "float64"
    hs = [float(x) for x in a.h.split(",")]
    angles = [float(x) for x in a.angles.split(",")]
    if not angles or angles[0] != 24.0:
        raise SystemExit("angles: the ladder must begin at 24 deg (its start state is the steady flow at 24 deg)")
    b = a.packings
    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    if a.stages is None:
        kv("setup", f"lx = {a.lx:g} d, h = {hs} d, angles = {angles} deg, packings = {b}, stiffness / "
           f"{st.stiffness_scale:g}, {dtype_name}, window {a.window:g} s, at most {a.max_s:g} s per angle")
    else:
        kv("setup", "tables of " + ", ".join(f"{d} (h = {', '.join(f'{h:g}' for h in hs)} d)" for d, hs in a.stages))

    def do_s24(h, tag):
        src = os.path.join(a.from_state, f"{tag}_s24.npz")

        def fn(_, cb):
            if not os.path.isfile(src):
                raise SystemExit(f"from-state: {src} is missing: run studies/dem_fig3/dem_fig3.py --h {h:g} "
                                 f"--lx {a.lx:g} {'--float32 ' if a.float32 else ''}first (its s24 stage)")
            sim, info = read_stage(src)
            return batch_sims([member(sim, k) for k in range(b)]), dict(source=src, s24_flowed_s=info.get("flowed_s"))
        return fn

    def do_angle(angle):
        @resumable
        def fn(sim, cb, resumed, carry):  # carry: flow_until_balanced's window (resumed: from a checkpoint)
            sim, res = steady_at(sim, angle, a.measure, st, on_chunk=cb, carry=carry)  # st.until_steady_s = --max-s
            keep = {k: res[k] for k in KEEP if k in res}
            keep["member_profiles"] = [{k: np.asarray(v) for k, v in p.items()} for p in keep["member_profiles"]]
            return sim, dict(res=keep)
        return fn

    if not a.tables:
        par = parents(angles)
        for h in hs:
            tag = f"h{h:g}_{st.stiffness_scale:g}_{dtype_name}"
            tree = {"s24": (None, do_s24(h, tag))}
            tree.update({f"a{x:g}": (par[x], do_angle(x)) for x in angles})
            sg = Stages(os.path.join(a.out, "state"), tag, tree, kv, a.quiet, {f"a{x:g}": a.max_s for x in angles})
            for x in angles:
                res = sg[f"a{x:g}"][1]["res"]
                kv(f"run_h{h:g}_a{x:g}", "u_top " + ", ".join(f"{u:.4f}" for u in np.atleast_1d(res["u_top_m_s"]))
                   + " m/s, bulk mu - tan " + ", ".join(f"{m:+.4f} +- {e:.4f}" for m, e in zip(
                       np.atleast_1d(res["mu_minus_tan"]), np.atleast_1d(res["mu_minus_tan_se"])))
                   + ", dU/dt/(g cos) " + ", ".join(f"{x:+.5f}" for x in np.atleast_1d(res["accel_over_g_cos"]))
                   + f", steady {list(map(bool, np.atleast_1d(res['steady_balance'])))}, "
                   f"passed at {res['passed_s']:.2f} s, flowed {res['flowed_s']:.2f} s")

    if a.stages is None:
        runs, local = assemble([(os.path.join(a.out, "state"), None, st)], units)
        if not runs:
            raise SystemExit(f"no angle stage in {a.out}/state yet")
        write_tables(a.out, runs, local, dataclasses.replace(st, packings=b))
    else:  # settings.json: the common settings, the steadiness window per campaign (and per run in runs.csv)
        sources = stage_sources(a.stages)
        st = sources[0][2]  # the settings common to all but the window
        runs, local = assemble(sources, units)
        missing = [f"{d}: h = {h:g} d" for d, hs in a.stages for h in hs if not any(r["h_over_d"] == h for r in runs)]
        if missing:
            raise SystemExit(f"stages: no angle stage for {', '.join(missing)}")
        write_tables(a.out, runs, local)
        write_json(os.path.join(a.out, "settings.json"), dict(
            dataclasses.asdict(st), steady_window_s=None,
            stages=[dict(dir=d, h_over_d=hs, steady_window_s=s.steady_window_s)
                    for (d, hs), (_, _, s) in zip(a.stages, sources)]))
    n_ok = sum(r["steady_balance"] for r in runs)
    kv("runs", f"{len(runs)} ({n_ok} steady by drift and momentum balance), {len(local)} bulk bins")
    mmt = np.array([r["mu_minus_tan"] for r in runs if r["steady_balance"]])
    if mmt.size:
        sd = np.nanstd(mmt, ddof=1) if mmt.size > 1 else np.nan
        kv("bulk_mu_minus_tan_of_steady_runs", f"mean {np.nanmean(mmt):+.4f} +- {sd / np.sqrt(mmt.size):.4f} "
           f"(sample std {sd:.4f}, {mmt.size} runs)")
    # the calibrations' inputs: the runs steady by both tests only
    ok = {r["run"] for r in runs if r["steady_balance"]}
    cal_runs = os.path.join(a.out, "runs_steady_balance.csv")
    cal_local = os.path.join(a.out, "local_steady_balance.csv")
    write_csv(cal_runs, [r for r in runs if r["run"] in ok])
    write_csv(cal_local, [dict(bk, steady=bk["run"] in ok) for bk in local if bk["run"] in ok])
    for loss in ("local", "steady") if ok else ():
        cmd = [sys.executable, "-m", "granular_jax.cli", "calibrate", "--runs", cal_runs, "--local", cal_local,
               "--loss", loss, "--out", os.path.join(a.out, f"cal_{loss}")]
        r = subprocess.run(cmd, capture_output=True, text=True)
        kv(f"calibrate_{loss}", (r.stdout.strip().splitlines() or [""])[-1] if r.returncode == 0
           else f"failed: {r.stderr.strip().splitlines()[-1]}")
    if not ok:
        kv("calibrate", "skipped: no run is steady by both tests yet")
        return 0
    rows = fits(a.out, kv)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    write_csv(os.path.join(a.out, "fits.csv"), [{k: r.get(k, float("nan")) for k in cols} for r in rows])
    kv("table_II", f"mu_s {TABLE_II['mu_s']}, beta {TABLE_II['beta']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
