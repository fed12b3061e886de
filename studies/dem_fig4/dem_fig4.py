"""The paper's Fig. 4 from the DEM: theta_start against the threshold u_t at 1 deg/s.

    python studies/dem_fig4/dem_fig4.py [--crossings studies/dem_fig4/crossings.csv] [--out studies/dem_fig4]

Reads the crossings of every threshold u_t in ``--ut`` that ``campaign.py`` found on each
packing's 1 deg/s start ramp (from rest at 8 deg, until the windowed u_top passes 0.2 m/s;
detection as in the DEM runs: u_top averaged over the trailing ``DETECT_WINDOW_S``). Writes

- ``angles.csv`` (:data:`granular_jax.tables.ANGLES`): one row per packing and threshold;
- ``fig4_continuum.csv``: the continuum's theta_start (transient, 1 deg/s) and eq 7's
  quasi-static angle for the same (h, u_t), with Table II's (mu_s, beta) and with the DEM
  calibration's (``--calibration``);
- ``fig4.png``: a) theta_start against h per u_t (the paper's Fig. 4: DEM markers, mean +- std
  over packings; continuum lines; eq 7 dashed), b) theta_start against u_t per h.

Prints ``key: value`` lines (mean +- sample std per (h, u_t) and the continuum's angle beside).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
UTS = "0.01,0.02,0.05,0.1,0.15,0.2"


def dem_angles(path: str, u_ts) -> list[dict]:
    """The rows of ``angles.csv`` from the campaign's ``crossings.csv`` (:mod:`campaign`: one
    row per thickness, packing and threshold; NaN where a packing never reached u_t)."""
    from granular_jax.dem.files import read_meta
    from granular_jax.io import read_csv

    c = read_csv(path)
    rows = []
    for h, k, u_t, th, rate, th0 in zip(c["h_over_d"], c["packing"], c["u_t_m_s"], c["theta_deg"], c["rate_deg_s"],
                                        c["theta0_deg"]):
        if not (np.isfinite(th) and any(abs(u_t - u) < 1e-12 for u in u_ts)):
            continue
        meta = read_meta(os.path.join(HERE, "packings", f"h{h:g}_p{int(k)}.npz"))
        rows.append(dict(protocol="start", h_over_d=float(h), d_m=float(meta["material"]["d"]), rate_deg_s=float(rate),
                         u_t_m_s=float(u_t), theta_deg=float(th), packing=int(k), theta0_deg=float(th0),
                         lx_over_d=float(meta["lx"]), stiffness_scale=float(meta["stiffness_scale"])))
    return rows


def continuum(hs, u_ts, rheologies: dict) -> list[dict]:
    """Transient theta_start at 1 deg/s and eq 7 for each (h, u_t) and rheology."""
    from granular_jax.params import Material, Rheology
    from granular_jax.rheology import theta_start_qs
    from granular_jax.sweep import sweep

    mat = Material()
    rows = []
    for name, (mu_s, beta) in rheologies.items():
        ds = sweep(h_over_d=hs, rate_deg_s=[1.0], u_t=u_ts, protocols=("start",), mu_s=[mu_s], beta=[beta],
                   progress=False)
        th = np.asarray(ds.theta_start).reshape(len(hs), len(u_ts))
        for i, h in enumerate(hs):
            for j, u_t in enumerate(u_ts):
                qs = float(np.rad2deg(theta_start_qs(h * mat.d, u_t, Rheology(mu_s=mu_s, beta=beta), mat)))
                rows.append(dict(rheology=name, mu_s=mu_s, beta=beta, h_over_d=h, u_t_m_s=u_t,
                                 theta_start_deg=float(th[i, j]), theta_start_qs_deg=qs))
    return rows


def figure(path: str, dem: list[dict], cont: list[dict], hs, u_ts, calibrated: str) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2))
    ax1, ax2 = fig.subplots(1, 2)
    colors = {u: c for u, c in zip(u_ts, ["#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02"])}
    for u_t in u_ts:
        c = colors[u_t]
        cc = [r for r in cont if r["rheology"] == calibrated and r["u_t_m_s"] == u_t]
        ax1.plot([r["h_over_d"] for r in cc], [r["theta_start_deg"] for r in cc], "-", color=c,
                 label=f"u_t = {u_t:g} m/s")
        ax1.plot([r["h_over_d"] for r in cc], [r["theta_start_qs_deg"] for r in cc], ":", color=c)
        for h in hs:
            th = np.array([r["theta_deg"] for r in dem if r["h_over_d"] == h and r["u_t_m_s"] == u_t])
            if th.size:
                ax1.errorbar(h, th.mean(), yerr=th.std(ddof=1) if th.size > 1 else 0, fmt="o", color=c,
                             ms=5, capsize=3)
    mu_s = next(r["mu_s"] for r in cont if r["rheology"] == calibrated)
    ax1.axhline(np.rad2deg(np.arctan(mu_s)), color="k", ls="--", lw=1, label="arctan mu_s")
    ax1.set(xlabel="h / d", ylabel="theta_start [deg]", title="a) 1 deg/s: DEM (markers), continuum (lines)")
    ax1.legend(fontsize=7)
    for h, c in zip(hs, ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728"]):
        cc = [r for r in cont if r["rheology"] == calibrated and r["h_over_d"] == h]
        ax2.plot([r["u_t_m_s"] for r in cc], [r["theta_start_deg"] for r in cc], "-", color=c, label=f"h = {h:g} d")
        ax2.plot([r["u_t_m_s"] for r in cc], [r["theta_start_qs_deg"] for r in cc], ":", color=c)
        for u_t in u_ts:
            th = np.array([r["theta_deg"] for r in dem if r["h_over_d"] == h and r["u_t_m_s"] == u_t])
            if th.size:
                ax2.errorbar(u_t, th.mean(), yerr=th.std(ddof=1) if th.size > 1 else 0, fmt="o", color=c, ms=5,
                             capsize=3)
    ax2.set(xlabel="u_t [m/s]", ylabel="theta_start [deg]",
            title="b) against the threshold (dotted: eq 7)")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crossings", default=os.path.join(HERE, "crossings.csv"), help="the campaign's table")
    ap.add_argument("--out", default=HERE)
    ap.add_argument("--ut", default=UTS, help="thresholds [m/s]")
    ap.add_argument("--calibration", default=os.path.join(HERE, "..", "dem_calibration", "combined", "cal_steady",
                                                          "calibration.json"))
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from granular_jax.io import write_csv
    from granular_jax.tables import write_angles

    u_ts = [float(x) for x in a.ut.split(",")]
    dem = dem_angles(a.crossings, u_ts)
    if not dem:
        print(f"no finished ramp in {a.crossings}", file=sys.stderr)
        return 2
    hs = sorted({r["h_over_d"] for r in dem})
    with open(a.calibration) as f:
        cal = json.load(f)
    rheologies = {"Table II": (0.274, 0.93), "DEM calibration": (float(cal["mu_s"]), float(cal["beta"]))}
    cont = continuum(hs, u_ts, rheologies)
    write_angles(os.path.join(a.out, "angles.csv"), dem)
    write_csv(os.path.join(a.out, "fig4_continuum.csv"), {k: [r[k] for r in cont] for k in cont[0]})
    figure(os.path.join(a.out, "fig4.png"), dem, cont, hs, u_ts, "DEM calibration")
    for h in hs:
        for u_t in u_ts:
            th = np.array([r["theta_deg"] for r in dem if r["h_over_d"] == h and r["u_t_m_s"] == u_t])
            c = {r["rheology"]: r for r in cont if r["h_over_d"] == h and r["u_t_m_s"] == u_t}
            sd = f" +- {th.std(ddof=1):.2f}" if th.size > 1 else ""
            print(f"theta_start_h{h:g}_ut{u_t:g}: {th.mean():.2f}{sd} deg (n = {th.size}); continuum "
                  f"{c['DEM calibration']['theta_start_deg']:.2f} (calibrated), {c['Table II']['theta_start_deg']:.2f} "
                  f"(Table II); eq 7 {c['DEM calibration']['theta_start_qs_deg']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
