"""The paper's Fig. 2 from the DEM: ``fig2.png`` from the campaign's tables beside the continuum.

    python studies/dem_fig2/dem_fig2.py [--dir studies/dem_fig2] [--h 110]

Reads ``DIR/series.csv`` and ``DIR/profiles.csv`` (``campaign.py``: the DEM ramps' u_top series
and the velocity profiles at 20 deg, per packing) and solves the continuum at the same h and rates
(:func:`granular_jax.continuum.ramps.flow_development`, the paper's Fig. 2 solver, as
``granular-jax history``) twice: with this DEM's own calibration (``campaign.CALIBRATION``, solid
lines) and with Table II (thin dotted). Eq 6 at the DEM calibration is the dashed black line.
Writes ``DIR/fig2.png`` (panels a-f as the paper's), ``DIR/fig2_continuum.csv`` (the continuum
histories) and prints ``key: value`` lines: per ramp the DEM's u_top at 18, 20 and 22 deg beside
the continuum's, and the lowest angle at which each stop ramp still flows (u_top above
``protocol.STOP_U_DEM``).

The DEM profiles' heights are taken above the base surface (z - ``measure.Z_BASE``), as the
continuum's, and drawn where phi >= ``PHI_PLOT``. Time origins, as the paper's: a start ramp's
t = 0 where theta = arctan mu_s (of the calibration each curve uses); a stop ramp's t = 0 at its
steady start.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
TABLE_II = dict(mu_s=0.274, beta=0.93)
PHI_PLOT = 0.05  # the DEM profiles' bins are drawn where phi is at least this (not the few grains above the top)


def read(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=HERE)
    ap.add_argument("--h", type=float, default=110.0, help="thickness [d] (the campaign's)")
    a = ap.parse_args(argv)
    sys.path.insert(0, HERE)
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from matplotlib.figure import Figure

    from campaign import CALIBRATION, PROFILE_DEG
    from granular_jax.dem.measure import Z_BASE
    from granular_jax.continuum.ramps import flow_development, history_tables
    from granular_jax.io import write_csv
    from granular_jax.params import Material, Rheology
    from granular_jax.protocol import STOP_U_DEM

    kv = lambda k, v: print(f"{k}: {v}", flush=True)  # noqa: E731
    mat = Material()
    ser = read(os.path.join(a.dir, "series.csv"))
    prof = read(os.path.join(a.dir, "profiles.csv")) if os.path.isfile(os.path.join(a.dir, "profiles.csv")) else []
    runs = sorted({(r["protocol"], float(r["rate_deg_s"])) for r in ser})
    rates = sorted({rate for _, rate in runs})
    packings = sorted({int(r["packing"]) for r in ser})
    h = a.h * mat.d
    cont = {}
    for name, cal in (("dem_calibration", CALIBRATION), ("table_II", TABLE_II)):
        cont[name] = flow_development(h, rates, Rheology(**cal), mat, profile_at_deg=PROFILE_DEG)
    rows, _ = history_tables(cont["dem_calibration"][0], mat, PROFILE_DEG)
    rows2, _ = history_tables(cont["table_II"][0], mat, PROFILE_DEG)
    write_csv(os.path.join(a.dir, "fig2_continuum.csv"), [dict(r, rheology="dem_calibration") for r in rows]
              + [dict(r, rheology="table_II") for r in rows2])

    def dem(prot, rate, k):
        sel = [r for r in ser if r["protocol"] == prot and float(r["rate_deg_s"]) == rate and int(r["packing"]) == k]
        return {c: np.array([float(r[c]) for r in sel]) for c in ("t_s", "theta_deg", "u_top_m_s")}

    def dem_profile(prot, rate, k):
        sel = [r for r in prof if r["protocol"] == prot and float(r["rate_deg_s"]) == rate and int(r["packing"]) == k]
        sel = [r for r in sel if r["u_m_s"] and float(r["phi"]) >= PHI_PLOT]  # (dense bins: not the dilute top)
        return (np.array([float(r["z_over_d"]) for r in sel]) - Z_BASE,  # above the base surface, as the continuum's
                np.array([float(r["u_m_s"]) for r in sel]))

    colours = {r: c for r, c in zip(sorted(rates, reverse=True), ("tab:red", "tab:blue", "tab:green"))}
    markers = ("o", "s", "^", "v")
    fig = Figure(figsize=(14, 8))
    axes = fig.subplots(2, 3)
    hist, qs = cont["dem_calibration"]
    hist2, _ = cont["table_II"]
    tan_s = {"dem_calibration": np.rad2deg(np.arctan(CALIBRATION["mu_s"])),
             "table_II": np.rad2deg(np.arctan(TABLE_II["mu_s"]))}
    for row, prot in enumerate(("start", "stop")):
        ax_p, ax_th, ax_t = axes[row]
        for rate in rates:
            c = colours[rate]
            for name, hh, ls, lw in (("dem_calibration", hist, "-", 2.0), ("table_II", hist2, ":", 1.2)):
                x = hh[(prot, rate)]
                lab = f"continuum {rate:g} deg/s" if name == "dem_calibration" else None
                if "u_profile_m_s" in x:
                    ax_p.plot(x["u_profile_m_s"], x["z_m"] / mat.d, ls, color=c, lw=lw, label=lab)
                ax_th.plot(x["theta_deg"], x["u_top_m_s"], ls, color=c, lw=lw)
                ax_t.plot(x["t_s"] - (x["t_qs_s"] if prot == "start" else 0.0), x["u_top_m_s"], ls, color=c, lw=lw)
            if (prot, rate) not in runs:
                continue
            for k in packings:
                d = dem(prot, rate, k)
                lab = f"DEM {rate:g} deg/s" if k == packings[0] else None
                every = max(1, len(d["t_s"]) // 60)
                kw = dict(ls="none", marker=markers[k % 4], ms=4, mfc="none", color=c)
                ax_th.plot(d["theta_deg"][::every], d["u_top_m_s"][::every], **kw)
                t0 = (tan_s["dem_calibration"] - d["theta_deg"][0]) / rate if prot == "start" else 0.0
                ax_t.plot(d["t_s"][::every] - t0, d["u_top_m_s"][::every], **kw)
                z, u = dem_profile(prot, rate, k)
                if z.size:
                    ax_p.plot(u[::2], z[::2], label=lab, **kw)
                for th in (18.0, 20.0, 22.0):
                    i = np.flatnonzero((d["theta_deg"] - th) * (d["theta_deg"][0] - th) <= 0)
                    x = hist[(prot, rate)]
                    j = np.argmin(np.abs(x["theta_deg"] - th))
                    if i.size:
                        kv(f"u_top_{prot}_{rate:g}_p{k}_at{th:g}", f"DEM {d['u_top_m_s'][i[0]]:.3f} m/s, continuum "
                           f"(DEM calibration) {x['u_top_m_s'][j]:.3f} m/s")
                if prot == "stop":
                    moving = d["theta_deg"][d["u_top_m_s"] > STOP_U_DEM]
                    kv(f"stop_{rate:g}_p{k}_lowest_flowing_deg", f"{moving.min():.2f} (u_top > {STOP_U_DEM:g} m/s)"
                       if moving.size else "none")
            if prot == "stop":
                x = hist[(prot, rate)]
                moving = x["theta_deg"][x["u_top_m_s"] > STOP_U_DEM]
                kv(f"stop_{rate:g}_continuum_lowest_flowing_deg", f"{moving.min():.2f}" if moving.size else "none")
        ax_p.plot(qs["u_profile_m_s"], qs["z_m"] / mat.d, "k--", label="eq 6 (DEM calibration)")
        th = qs["theta_deg"]
        keep = th >= 8.0 if prot == "start" else th <= 24.0
        ax_th.plot(th[keep], qs["u_top_m_s"][keep], "k--")
        ax_p.set(xlabel="u [m/s]", ylabel="z / d (above the base surface)",
                 title=f"{'ad'[row]}) {prot}: u(z) at θ = {PROFILE_DEG:g}°")
        ax_th.set(xlabel="θ [deg]", ylabel="u_top [m/s]", title=f"{'be'[row]}) {prot}: u_top against θ")
        ax_t.set(xlabel="t [s]" + (" (0 at θ = arctan μ_s)" if prot == "start" else " (0 at the steady start)"),
                 ylabel="u_top [m/s]", title=f"{'cf'[row]}) {prot}: u_top against t")
        if prot == "start":
            ax_th.set_xlim(14.0, 25.0)
            ax_t.set_xlim(-3.0, None)
        for ax in (ax_p, ax_th, ax_t):
            ax.grid(alpha=0.3)
        ax_p.legend(fontsize=7)
    fig.suptitle(f"h = {a.h:g} d: DEM (markers, one per packing), continuum with the DEM's calibration μ_s = "
                 f"{CALIBRATION['mu_s']}, β = {CALIBRATION['beta']} (solid) and with Table II (dotted)", y=1.0)
    fig.tight_layout()
    out = os.path.join(a.dir, "fig2.png")
    fig.savefig(out, dpi=110, bbox_inches="tight")
    kv("wrote", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
