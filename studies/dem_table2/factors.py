"""Why not Table II: one table of factors (issue 30, item 2), from the data already in the repository.

Every row is a fit of the steady loss (eq 6's u_top(theta, h), or a variant of it) by the package's
least-squares core (:func:`granular_jax.fitting.least_squares`, Levenberg-Marquardt on log-parameters,
Gauss-Newton standard errors scaled by the residual variance s^2 = chi^2 / (m - n), the package's
default), so all standard errors are computed the same way. The baseline is the calibration of
``studies/dem_calibration`` (45 steady runs, h = 10-40 d, 20-25 deg, L_x = 40 d, / 100, float32):

- baseline: eq 6, weights u_top_std_m_s (as ``granular-jax calibrate --loss steady``);
- thickness: the same fit on h = 30, 40 d; on h = 10, 20 d; on each h;
- offset: eq 6 with h replaced by h - delta (delta fitted, in d); and with h = the measured surface;
- nonlinear: mu(I) = mu_s + (mu_2 - mu_s) / (I_0 / I + 1) through the Bagnold profile,
  u_top = (2/3) I(theta) sqrt(phi g cos theta) h^{3/2} / d, I(theta) = I_0 (tan - mu_s) / (mu_2 - tan);
  fitted as (mu_s, beta = (mu_2 - mu_s) / I_0, the initial slope, I_0), so beta's standard error is
  the covariance's; mu_2 by the delta method;
- range: the fit on the lowest angles (20-21, 20-22 deg) and the highest (23-25, 24-25 deg);
- box, stiffness: ``studies/dem_stiffness``'s L_x = h = 20 d runs at 22 and 24 deg (/ 100 float32,
  / 10 float64) beside the calibration's own h = 20 d runs at the same angles (L_x = 40 d);
- engine: ``studies/lammps_engine``'s steady 24 deg runs (ours and LAMMPS, the same two packings,
  L_x = h = 20 d): one angle, so mu_s with beta fixed at the baseline's;
- rows the data cannot support: NaN, n_runs 0 (the README gives the commands that would fill them).

Writes factors.csv, nonlinear_profile.csv and factors.png beside this file; prints ``key: value`` lines.
No DEM is run. Usage: ``python studies/dem_table2/factors.py`` (about 20 CPU-s).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from granular_jax import tables  # noqa: E402
from granular_jax.calibrate import steady_guess, steady_term  # noqa: E402
from granular_jax.fitting import Term, evaluate, least_squares  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
RUNS = os.path.join(ROOT, "studies", "dem_calibration", "combined", "runs_steady_balance.csv")
STIFFNESS = os.path.join(ROOT, "studies", "dem_stiffness", "stiffness.csv")
LAMMPS = os.path.join(ROOT, "studies", "lammps_engine", "bench_steady_long.txt")
THICK = os.path.join(HERE, "thick", "runs_steady_balance.csv")  # run_ladder.sh: the h = 60, 80 d ladders
TABLE2 = dict(mu_s=0.274, beta=0.93, phi=0.52)
OFF0 = 20.0  # the offset is fitted as off = delta / d + OFF0 > 0 (log-parameters): delta > -20 d
COLUMNS = ("factor", "setting", "mu_s", "mu_s_stderr", "beta", "beta_stderr", "n_runs", "chi2_dof", "note")


# ----------------------------------------------------------------------------- models


def bagnold_u_top(I, theta, h, d, phi, g):
    """u_top [m/s] of a Bagnold layer at uniform inertial number I: (2/3) I sqrt(phi g cos) h^{3/2} / d."""
    return 2.0 / 3.0 * I * jnp.sqrt(phi * g * jnp.cos(theta)) * h**1.5 / d


def inertial_number_nonlinear(params, theta):
    """I solving mu_s + (mu_2 - mu_s) / (I_0 / I + 1) = tan theta, mu_2 = mu_s + beta I_0 (beta the
    slope at I = 0): I = I_0 (tan - mu_s) / (mu_2 - tan); I_0 -> inf gives (tan - mu_s) / beta (eq 6)."""
    t = jnp.tan(theta)
    mu2 = params["mu_s"] + params["beta"] * params["I_0"]
    return params["I_0"] * (t - params["mu_s"]) / (mu2 - t)


def nonlinear_u_top(params, theta, h, d, phi, g=9.81):
    return bagnold_u_top(inertial_number_nonlinear(params, theta), theta, h, d, phi, g)


def offset_u_top(params, theta, h, d, phi, g=9.81):
    """eq 6 with h -> h - delta, delta = (off - OFF0) d."""
    I = (jnp.tan(theta) - params["mu_s"]) / params["beta"]
    return bagnold_u_top(I, theta, h - (params["off"] - OFF0) * d, d, phi, g)


def _nonlinear_fn(params, data):
    u = nonlinear_u_top(params, data["theta"], data["h"], data["d"], data["phi"], data["g"])
    return (u - data["u"]) / data["sigma"]


def _offset_fn(params, data):
    u = offset_u_top(params, data["theta"], data["h"], data["d"], data["phi"], data["g"])
    return (u - data["u"]) / data["sigma"]


def nonlinear_term(steady: Term) -> Term:
    """The nonlinear mu(I) loss on the data of a :func:`steady_term` (same rows, same weights)."""
    return Term(_nonlinear_fn, steady.data, False, "steady nonlinear")


def offset_term(steady: Term) -> Term:
    """eq 6 with a thickness offset on the data of a :func:`steady_term`."""
    return Term(_offset_fn, steady.data, False, "steady offset")


def fit_nonlinear(steady: Term, starts=(1.0, 3.0, 10.0, 30.0)):
    """(mu_s, beta, I_0) from several I_0 starts (the lowest loss wins); mu_2 and its stderr by the
    delta method. Returns (FitResult, mu_2, mu_2_stderr)."""
    best = None
    lin = steady_linear(steady)
    for i0 in starts:
        x0 = dict(mu_s=lin.values["mu_s"], beta=lin.values["beta"], I_0=i0)
        try:
            r = least_squares([nonlinear_term(steady)], x0, fit=("mu_s", "beta", "I_0"), max_iter=300)
        except ValueError:
            continue
        if best is None or r.loss < best.loss:
            best = r
    v = best.values
    grad = np.array([1.0, v["I_0"], v["beta"]])  # d mu_2 / d (mu_s, beta, I_0)
    mu2 = v["mu_s"] + v["beta"] * v["I_0"]
    return best, mu2, float(np.sqrt(grad @ best.cov @ grad))


def fit_offset(steady: Term):
    lin = steady_linear(steady)
    x0 = dict(mu_s=lin.values["mu_s"], beta=lin.values["beta"], off=OFF0)
    return least_squares([offset_term(steady)], x0, fit=("mu_s", "beta", "off"), max_iter=300)


def steady_linear(steady: Term, fit=("mu_s", "beta"), fixed=None, x0=None):
    """eq 6 fitted by the core, started from the linearised eq 6 (as ``calibrate``)."""
    d = steady.data
    if x0 is None:
        x0 = steady_guess(np.rad2deg(np.asarray(d["theta"])), np.asarray(d["h"]), np.asarray(d["u"]),
                          np.asarray(d["d"]), np.asarray(d["phi"]))
    return least_squares([steady], x0, fit=fit, fixed=fixed)


# ----------------------------------------------------------------------------- data


def read_calibration(path=RUNS):
    runs = tables.read_runs(path, min_points=2)
    s = tables.steady_data(runs)
    rows = s["rows"]
    s.update(h_over_d=runs["h_over_d"][rows], packing=runs["packing"][rows],
             h_surface_over_d=runs["h_surface_over_d"][rows])
    return s


def merged(a, b):
    """Two read_calibration dicts as one (their per-run arrays concatenated)."""
    n = len(a["angle_deg"])
    return {k: np.concatenate([a[k], b[k]]) for k, v in a.items() if isinstance(v, np.ndarray) and len(v) == n}


def term_of(s, mask=None, h_m=None, phi=None, sigma="table"):
    m = np.ones(len(s["angle_deg"]), bool) if mask is None else np.asarray(mask)
    h = s["h_m"] if h_m is None else h_m
    ph = s["phi"] if phi is None else np.broadcast_to(phi, m.shape)
    sig = s["sigma"][m] if sigma == "table" else None
    return steady_term(s["angle_deg"][m], h[m], s["u_top_m_s"][m], s["d_m"][m], ph[m], sig)


def read_stiffness(path=STIFFNESS):
    """{(scale, dtype): {angle: (u_packing0, u_packing1)}} of the steady runs of studies/dem_stiffness."""
    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            m = re.fullmatch(r"u_top_(\d+)_m_s", r["quantity"])
            if m:
                out.setdefault((float(r["stiffness_scale"]), r["dtype"]), {})[int(m.group(1))] = (
                    float(r["m0"]), float(r["m1"]))
    return out


def read_lammps(path=LAMMPS, block="0.5s"):
    """{engine: [(u_top, block stderr) per packing]} of the 3 s steady 24 deg runs (0.5 s blocks)."""
    out = {}
    pat = re.compile(rf"u_top_24_(ours|lammps)_(\d)_block_{re.escape(block)}_m_s: ([0-9.]+) \+- ([0-9.]+)")
    with open(path) as f:
        for line in f:
            m = pat.match(line.strip())
            if m:
                out.setdefault(m.group(1), []).append((float(m.group(3)), float(m.group(4))))
    return out


# ----------------------------------------------------------------------------- rows


def write_table(path, rows):
    """CSV with the keys of the first row; floats to 6 significant digits, not measured as NaN."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(rows[0]))
        for r in rows:
            w.writerow([("NaN" if not math.isfinite(v) else f"{v:.5g}") if isinstance(v, float) else v
                        for v in r.values()])


def chi2_dof(r):
    n = len(r.names)
    return r.chi2 / (r.n_points - n) if r.n_points > n else math.nan


def row(factor, setting, r, n_runs, note="", beta_fixed=None):
    if beta_fixed is not None:
        beta, beta_se = beta_fixed, math.nan
    else:
        beta, beta_se = r.values["beta"], r.stderr["beta"]
    return dict(factor=factor, setting=setting, mu_s=r.values["mu_s"], mu_s_stderr=r.stderr["mu_s"], beta=beta,
                beta_stderr=beta_se, n_runs=int(n_runs), chi2_dof=chi2_dof(r), note=note)


def missing(factor, setting, note):
    return dict(factor=factor, setting=setting, mu_s=math.nan, mu_s_stderr=math.nan, beta=math.nan,
                beta_stderr=math.nan, n_runs=0, chi2_dof=math.nan, note=note)


def diff_note(a, b, what):
    """'a - b' of mu_s and beta with the independent standard errors combined."""
    dm = a.values["mu_s"] - b.values["mu_s"]
    sm = math.hypot(a.stderr["mu_s"], b.stderr["mu_s"])
    db = a.values["beta"] - b.values["beta"]
    sb = math.hypot(a.stderr["beta"], b.stderr["beta"])
    return f"minus {what}: mu_s {dm:+.4f} +- {sm:.4f}, beta {db:+.3f} +- {sb:.3f}"


def jackknife(s, groups):
    """Delete-one-group jackknife standard errors of the baseline (mu_s, beta)."""
    keys = sorted(set(groups))
    vals = []
    for k in keys:
        r = steady_linear(term_of(s, groups != k))
        vals.append([r.values["mu_s"], r.values["beta"]])
    v = np.array(vals)
    g = len(keys)
    return np.sqrt((g - 1) / g * np.sum((v - v.mean(0)) ** 2, axis=0)), g


def pure_error(s, hs=None):
    """chi^2 per pair of the packing replicates: sum over (h, angle) with two packings of
    (u_0 - u_1)^2 / (s_0^2 + s_1^2), over the number of pairs (1 if the weights were the errors)."""
    out = []
    for h in (np.unique(s["h_over_d"]) if hs is None else hs):
        for a in np.unique(s["angle_deg"]):
            m = (s["h_over_d"] == h) & (s["angle_deg"] == a)
            if m.sum() == 2:
                u, sg = s["u_top_m_s"][m], s["sigma"][m]
                out.append((u[0] - u[1]) ** 2 / (sg[0] ** 2 + sg[1] ** 2))
    return float(np.mean(out)), len(out)


def figure(path, s, base, nl, off):
    from matplotlib.figure import Figure

    th = np.deg2rad(s["angle_deg"])
    ib = 3 * s["u_top_m_s"] * s["d_m"] / (2 * np.sqrt(s["phi"] * 9.81 * np.cos(th)) * s["h_m"] ** 1.5)
    grid = np.deg2rad(np.linspace(19.5, 25.5, 200))
    tg = np.tan(grid)
    fig = Figure(figsize=(11, 4.4))
    ax, bx = fig.subplots(1, 2)
    colors = dict(zip((10.0, 20.0, 30.0, 40.0), ("C0", "C1", "C2", "C3"), strict=True))
    for h, c in colors.items():
        m = s["h_over_d"] == h
        ax.plot(s["angle_deg"][m], ib[m], "o", color=c, ms=5, label=f"DEM h = {h:g} d")
    vb = base.values
    ax.plot(np.rad2deg(grid), (tg - vb["mu_s"]) / vb["beta"], "k-",
            label=f"eq 6 fit: mu_s {vb['mu_s']:.4f}, beta {vb['beta']:.3f}")
    ax.plot(np.rad2deg(grid), (tg - TABLE2["mu_s"]) / TABLE2["beta"], "k--", label="Table II: 0.274, 0.93")
    vn = nl.values
    inl = np.asarray(inertial_number_nonlinear({k: jnp.asarray(v) for k, v in vn.items()}, jnp.asarray(grid)))
    ax.plot(np.rad2deg(grid), inl, "m-.", label=f"nonlinear: mu_s {vn['mu_s']:.3f}, beta {vn['beta']:.3f}, "
                                                f"I_0 {vn['I_0']:.2g}")
    ax.set_xlabel("theta [deg]")
    ax.set_ylabel("I_B = 3 u_top d / (2 sqrt(phi g cos theta) h^1.5)")
    ax.set_title("(a) the steady runs as Bagnold inertial numbers")
    ax.legend(fontsize=7.5)
    # (b) relative miss against the baseline eq 6 fit
    ub = np.asarray(term_of(s).fn(base.values, term_of(s).data)) * s["sigma"] + s["u_top_m_s"]
    for h, c in colors.items():
        m = s["h_over_d"] == h
        bx.plot(s["angle_deg"][m], s["u_top_m_s"][m] / ub[m] - 1, "o", color=c, ms=5, label=f"DEM h = {h:g} d")
        p = {k: jnp.asarray(v) for k, v in off.values.items()}
        hm = h * 0.00075
        ratio = (np.asarray(offset_u_top(p, jnp.asarray(grid), hm, 0.00075, 0.527))
                 / np.asarray(bagnold_u_top((tg - vb["mu_s"]) / vb["beta"], grid, hm, 0.00075, 0.527, 9.81)))
        bx.plot(np.rad2deg(grid), ratio - 1, ":", color=c)
    t2 = ((tg - TABLE2["mu_s"]) / TABLE2["beta"]) / ((tg - vb["mu_s"]) / vb["beta"])
    bx.plot(np.rad2deg(grid), t2 - 1, "k--", label="Table II (same phi)")
    bx.plot(np.rad2deg(grid), inl / ((tg - vb["mu_s"]) / vb["beta"]) - 1, "m-.", label="nonlinear fit")
    bx.axhline(0, color="k", lw=0.8)
    bx.set_xlabel("theta [deg]")
    bx.set_ylabel("u_top / baseline eq 6 - 1")
    bx.set_ylim(-0.2, 0.2)
    bx.set_title(f"(b) against the baseline; dotted: offset fit, delta = {off.values['off'] - OFF0:+.2f} d")
    bx.legend(fontsize=7.5, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=HERE, help="folder of factors.csv, nonlinear_profile.csv, factors.png")
    ap.add_argument("--no-figure", action="store_true")
    ap.add_argument("--thick", default=THICK, help="runs_steady_balance.csv of the thick ladders (if it exists)")
    a = ap.parse_args(argv)
    t0, w0 = time.process_time(), time.perf_counter()
    out = []
    s = read_calibration()
    n = len(s["angle_deg"])
    full = term_of(s)

    # baseline
    base = steady_linear(full)
    out.append(row("baseline", "eq 6, h = 10-40 d, 20-25 deg, L_x = 40 d, / 100 (studies/dem_calibration)", base, n,
                   "as combined/cal_steady; stderr scaled by sqrt(chi2_dof)"))
    vb = base.values
    print(f"baseline_mu_s: {vb['mu_s']:.4f} +- {base.stderr['mu_s']:.4f}")
    print(f"baseline_beta: {vb['beta']:.3f} +- {base.stderr['beta']:.3f}")
    print(f"baseline_chi2: {base.chi2:.1f} for {n} runs (chi2/dof {chi2_dof(base):.2f})")
    k = math.sqrt(chi2_dof(base))
    print(f"baseline_unscaled_stderr: mu_s {base.stderr['mu_s'] / k:.4f}, beta {base.stderr['beta'] / k:.4f} "
          "(absolute sigma: the weights taken as the errors)")
    pe, npairs = pure_error(s)
    print(f"pure_error_chi2_per_pair: {pe:.2f} ({npairs} packing pairs)")
    for hh in (10.0, 20.0, 30.0, 40.0):
        pe_h, np_h = pure_error(s, [hh])
        print(f"pure_error_chi2_per_pair_h{hh:g}: {pe_h:.2f} ({np_h} pairs)")
    grp = np.array([f"{h:g}_{p:g}" for h, p in zip(s["h_over_d"], s["packing"], strict=True)])
    jk, g = jackknife(s, grp)
    print(f"baseline_jackknife_stderr: mu_s {jk[0]:.4f}, beta {jk[1]:.4f} (delete one of {g} (h, packing) ladders)")
    jh, gh = jackknife(s, s["h_over_d"])
    print(f"baseline_jackknife_stderr_by_h: mu_s {jh[0]:.4f}, beta {jh[1]:.4f} (delete one of {gh} thicknesses)")
    loss_t2 = evaluate([full], dict(mu_s=TABLE2["mu_s"], beta=TABLE2["beta"]))[0]
    print(f"table2_chi2_on_these_runs: {2 * loss_t2:.1f} (baseline {base.chi2:.1f}; "
          f"(chi2 - chi2_min) / s^2 = {(2 * loss_t2 - base.chi2) / chi2_dof(base):.1f})")
    phi52 = steady_linear(term_of(s, phi=TABLE2["phi"]))
    print(f"phi_0.52_variant: mu_s {phi52.values['mu_s']:.4f} +- {phi52.stderr['mu_s']:.4f}, "
          f"beta {phi52.values['beta']:.3f} +- {phi52.stderr['beta']:.3f} (every run at Table II's phi)")
    print(f"phi_of_the_runs: {s['phi'].min():.3f}-{s['phi'].max():.3f}, mean {s['phi'].mean():.3f}")

    # thickness
    h = s["h_over_d"]
    for setting, m in (("h = 30, 40 d (thick)", h >= 30), ("h = 10, 20 d (thin)", h <= 20),
                       ("h = 10 d", h == 10), ("h = 20 d", h == 20), ("h = 30 d", h == 30), ("h = 40 d", h == 40)):
        r = steady_linear(term_of(s, m))
        out.append(row("thickness", setting, r, m.sum()))
    per_h = [r for r in out if r["factor"] == "thickness" and r["setting"].startswith("h = ") and "," not in
             r["setting"]]
    hh = np.array([float(r["setting"].split()[2]) for r in per_h])
    bb, sb = np.array([r["beta"] for r in per_h]), np.array([r["beta_stderr"] for r in per_h])
    (slope, icpt), cov = np.polyfit(hh, bb, 1, w=1 / sb, cov="unscaled")
    print(f"beta_vs_h: slope {slope:.5f} +- {np.sqrt(cov[0, 0]):.5f} per d (weighted line through the 4 per-h "
          f"betas); reaches 0.93 at h = {(0.93 - icpt) / slope:.0f} d if extrapolated linearly")
    thick = steady_linear(term_of(s, h >= 30))
    out[1]["note"] = diff_note(thick, base, "baseline (overlapping data: the stderrs are not independent)")
    trend = (slope, icpt)

    # offset
    off = fit_offset(full)
    delta = off.values["off"] - OFF0
    out.append(row("offset", "eq 6 with h - delta, delta fitted", off, n,
                   f"delta = {delta:+.3f} +- {off.stderr['off']:.3f} d (h the mass thickness at phi 0.52; negative: "
                   f"the layer flows as if thicker, shear reaching into the rough base); chi2 {off.chi2:.1f} "
                   f"vs {base.chi2:.1f}"))
    print(f"offset_delta_d: {delta:+.3f} +- {off.stderr['off']:.3f}")
    print(f"offset_chi2: {off.chi2:.1f} (baseline {base.chi2:.1f}; F = {(base.chi2 - off.chi2) / chi2_dof(off):.1f})")
    surf = steady_linear(term_of(s, h_m=s["h_surface_over_d"] * s["d_m"]))
    out.append(row("offset", "eq 6 with h = measured surface (h_surface_over_d)", surf, n,
                   f"h_surface - h = {np.min(s['h_surface_over_d'] - h):g} to "
                   f"{np.max(s['h_surface_over_d'] - h):g} d (1 d bins)"))

    # thick layers (run_ladder.sh): each h beside what the linear trend and the offset model predict for it
    if os.path.isfile(a.thick):
        t = read_calibration(a.thick)
        for hh in sorted(set(t["h_over_d"])):
            m = t["h_over_d"] == hh
            r = steady_linear(term_of(t, m))
            lin, offp = trend[1] + trend[0] * hh, off.values["beta"] * (hh / (hh - delta)) ** 1.5
            out.append(row("thickness", f"h = {hh:g} d (run_ladder.sh)", r, m.sum(),
                           f"beta predicted: {lin:.3f} by the linear trend of h = 10-40 d, {offp:.3f} by the offset "
                           f"fit (delta {delta:+.2f} d)"))
            print(f"thick_h{hh:g}: mu_s {r.values['mu_s']:.4f} +- {r.stderr['mu_s']:.4f}, beta {r.values['beta']:.3f} "
                  f"+- {r.stderr['beta']:.3f} ({m.sum()} runs); predicted beta {lin:.3f} (linear), {offp:.3f} (offset)")
        both = merged(s, t)
        r = steady_linear(term_of(both))
        hs = sorted(set(both["h_over_d"]))
        out.append(row("thickness", f"h = {', '.join(f'{x:g}' for x in hs)} d (all)", r, len(both["angle_deg"]),
                       diff_note(r, base, "baseline (overlapping data)")))
    else:
        out.append(missing("thickness", "h = 60, 80 d (layers to >= 80 d)", "needs new runs (README: run_ladder.sh)"))

    phi_ref = 0.52  # granular_jax.dem.prepare: h = M / (rho phi_ref d L_x), the mass thickness at 0.52
    mass = steady_linear(term_of(s, h_m=s["h_m"] * phi_ref / s["phi"]))
    out.append(row("offset", "eq 6 with h = mass thickness at the measured phi, h 0.52 / phi", mass, n,
                   f"base stress exact; h 0.52 / phi = {np.min(phi_ref / s['phi']):.3f}-"
                   f"{np.max(phi_ref / s['phi']):.3f} h"))
    off_m = fit_offset(term_of(s, h_m=s["h_m"] * phi_ref / s["phi"]))
    out.append(row("offset", "eq 6 with h 0.52 / phi - delta, delta fitted", off_m, n,
                   f"delta = {off_m.values['off'] - OFF0:+.3f} +- {off_m.stderr['off']:.3f} d; "
                   f"chi2 {off_m.chi2:.1f} vs {mass.chi2:.1f} without delta"))
    out.append(row("offset", "eq 6 with phi = 0.52 (Table II's) and h (the mass thickness at 0.52)", phi52, n,
                   "base stress exact; the package's h is defined at phi_ref = 0.52"))

    # nonlinear
    nl, mu2, mu2_se = fit_nonlinear(full)
    vn, sn = nl.values, nl.stderr
    out.append(row("nonlinear", "mu_s + (mu_2 - mu_s) / (I_0 / I + 1); beta = (mu_2 - mu_s) / I_0", nl, n,
                   f"I_0 = {vn['I_0']:.3g} +- {sn['I_0']:.2g}, mu_2 = {mu2:.3g} +- {mu2_se:.2g}; "
                   f"chi2 {nl.chi2:.1f} vs {base.chi2:.1f} (1 more parameter)"))
    print(f"nonlinear: mu_s {vn['mu_s']:.4f} +- {sn['mu_s']:.4f}, beta {vn['beta']:.3f} +- {sn['beta']:.3f}, "
          f"I_0 {vn['I_0']:.3g} +- {sn['I_0']:.2g}, mu_2 {mu2:.3g} +- {mu2_se:.2g}, chi2 {nl.chi2:.1f}")
    print(f"nonlinear_F: {(base.chi2 - nl.chi2) / chi2_dof(nl):.2f} (1 extra parameter; F(1, {n - 3}) 5 %: 4.07)")
    tan = least_squares([nonlinear_term(full)], dict(I_0=1.0), fit=("I_0",),
                        fixed=dict(mu_s=TABLE2["mu_s"], beta=TABLE2["beta"]), max_iter=300)
    print(f"table2_as_tangent: mu_s 0.274, beta 0.93 fixed, I_0 {tan.values['I_0']:.3f} +- "
          f"{tan.stderr['I_0']:.3f}, mu_2 {0.274 + 0.93 * tan.values['I_0']:.3f}, chi2 {tan.chi2:.1f}, "
          f"(chi2 - chi2_nonlinear) / s^2 = {(tan.chi2 - nl.chi2) / chi2_dof(nl):.1f} (2 parameters fixed)")
    prof = []
    for i0 in (0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0):
        lin = base.values
        r = least_squares([nonlinear_term(full)], dict(mu_s=lin["mu_s"] * 0.95, beta=lin["beta"] * 1.2),
                          fit=("mu_s", "beta"), fixed=dict(I_0=i0), max_iter=300)
        prof.append(dict(I_0=i0, mu_s=r.values["mu_s"], mu_s_stderr=r.stderr["mu_s"], beta=r.values["beta"],
                         beta_stderr=r.stderr["beta"], mu_2=r.values["mu_s"] + r.values["beta"] * i0, chi2=r.chi2,
                         dchi2_over_s2=(r.chi2 - nl.chi2) / chi2_dof(nl)))
    write_table(os.path.join(a.out, "nonlinear_profile.csv"), prof)
    for p in prof:
        print(f"profile_I0_{p['I_0']:g}: mu_s {p['mu_s']:.4f}, beta {p['beta']:.3f}, mu_2 {p['mu_2']:.3f}, "
              f"chi2 {p['chi2']:.1f}, dchi2/s2 {p['dchi2_over_s2']:.1f}")

    # range of I
    ang = s["angle_deg"]
    for setting, m in (("20-21 deg (lowest)", ang <= 21), ("20-22 deg", ang <= 22), ("23-25 deg", ang >= 23),
                       ("24-25 deg (highest)", ang >= 24)):
        r = steady_linear(term_of(s, m))
        I = (np.tan(np.deg2rad(ang[m])) - vb["mu_s"]) / vb["beta"]
        out.append(row("range", setting, r, m.sum(), f"I (eq 6, baseline) {I.min():.3f}-{I.max():.3f}"))
    out.append(missing("range", "below 20 deg, down to the lowest steady angle (I < 0.07)", "needs new runs (README)"))

    # box and stiffness: h = 20 d, 22 and 24 deg, relative weights (dem_stiffness has no per-run spread)
    st = read_stiffness()
    phi_at = {a_: float(np.mean(s["phi"][(h == 20) & (ang == a_)])) for a_ in (22, 24)}
    d_m = float(s["d_m"][0])

    def pair_fit(by_angle):
        aa, uu = [], []
        for a_, us in sorted(by_angle.items()):
            aa += [a_] * len(us)
            uu += list(us)
        aa = np.array(aa, float)
        t = steady_term(aa, np.full(aa.shape, 20 * d_m), np.array(uu), d_m, np.array([phi_at[x] for x in aa]))
        return steady_linear(t), len(uu)

    m40 = (h == 20) & np.isin(ang, (22, 24))
    cal40 = {a_: tuple(s["u_top_m_s"][m40 & (ang == a_)]) for a_ in (22, 24)}
    r40, n40 = pair_fit(cal40)
    r20, n20 = pair_fit(st[(100.0, "float32")])
    r10, n10 = pair_fit(st[(10.0, "float64")])
    phi_note = f"phi {phi_at[22]:.3f} / {phi_at[24]:.3f} (22 / 24 deg, the calibration's h = 20 d runs)"
    out.append(row("box", "L_x = 40 d, h = 20 d, 22 + 24 deg (calibration runs, relative weights)", r40, n40,
                   "reference of the box and stiffness rows"))
    out.append(row("box", "L_x = 20 d, h = 20 d, 22 + 24 deg (studies/dem_stiffness / 100)", r20, n20,
                   diff_note(r20, r40, "L_x = 40 d") + "; " + phi_note))
    out.append(missing("box", "L_x = 80 d, h = 20 d", "needs new runs (README)"))
    out.append(missing("box", "L_x = 200 d, h = 20 d (the paper's)", "needs new runs (README)"))
    out.append(row("stiffness", "/ 100 float32, L_x = h = 20 d, 22 + 24 deg (studies/dem_stiffness)", r20, n20,
                   "reference of the stiffness row (= box L_x = 20 d)"))
    out.append(row("stiffness", "/ 10 float64, L_x = h = 20 d, 22 + 24 deg (studies/dem_stiffness)", r10, n10,
                   diff_note(r10, r20, "/ 100") + "; " + phi_note))
    out.append(missing("stiffness", "/ 10 float64 at 20-22 deg, the calibration ladder (h = 10-40 d, L_x = 40 d)",
                       "needs new runs (README)"))

    # engine: one angle, beta fixed at the baseline
    lm = read_lammps()
    eng = {}
    for e in ("ours", "lammps"):
        u = np.array([x[0] for x in lm[e]])
        sg = np.array([x[1] for x in lm[e]])
        t = steady_term(np.full(u.shape, 24.0), np.full(u.shape, 20 * d_m), u, d_m, np.full(u.shape, phi_at[24]), sg)
        eng[e] = steady_linear(t, fit=("mu_s",), fixed=dict(beta=vb["beta"]), x0=dict(mu_s=vb["mu_s"]))
    dm = eng["lammps"].values["mu_s"] - eng["ours"].values["mu_s"]
    sm = math.hypot(eng["lammps"].stderr["mu_s"], eng["ours"].stderr["mu_s"])
    for e, name in (("ours", "ours"), ("lammps", "LAMMPS")):
        out.append(row("engine", f"{name}, 24 deg only, L_x = h = 20 d, 3 s, beta fixed at the baseline's", eng[e],
                       len(lm[e]), "one angle: mu_s only; u_top per packing +- 0.5 s block stderr "
                       "(studies/lammps_engine/bench_steady_long.txt)"
                       + (f"; minus ours: mu_s {dm:+.4f} +- {sm:.4f}" if e == "lammps" else ""),
                       beta_fixed=vb["beta"]))
    out.append(missing("engine", "LAMMPS, the calibration ladder (h = 10-40 d, 20-25 deg, L_x = 40 d)",
                       "needs new runs (README)"))

    order = ("baseline", "engine", "box", "thickness", "stiffness", "offset", "nonlinear", "range")
    out.sort(key=lambda r: order.index(r["factor"]))
    first = {f: i for i, f in reversed(list(enumerate(r["factor"] for r in out)))}
    out.sort(key=lambda r: first[r["factor"]])  # stable: each factor's rows together, in the order computed
    write_table(os.path.join(a.out, "factors.csv"), [{c: r[c] for c in COLUMNS} for r in out])
    for r in out:
        print(f"row: {r['factor']} | {r['setting']} | mu_s {r['mu_s']:.4f} +- {r['mu_s_stderr']:.4f} | "
              f"beta {r['beta']:.3f} +- {r['beta_stderr']:.3f} | n {r['n_runs']} | chi2/dof {r['chi2_dof']:.3g}")
    if not a.no_figure:
        figure(os.path.join(a.out, "factors.png"), s, base, nl, off)
    print(f"cpu_s: {time.process_time() - t0:.1f}")
    print(f"wall_s: {time.perf_counter() - w0:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
