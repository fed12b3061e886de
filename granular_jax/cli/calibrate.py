"""``granular-jax calibrate``: fit mu_s, beta (optionally phi) to flow-curve tables.

    granular-jax calibrate --runs runs.csv [--local local.csv]
        [--timeseries RUN/timeseries.csv ...] --loss local|steady|transient[,...] --out CAL

Writes CAL/calibration.json (mu_s, beta, mu_s_stderr, beta_stderr, loss, iterations, data)
and CAL/calibration.png (mu against I with the fitted line; u_top against angle per
thickness with eq 6). Everything is validated before anything is written.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np


def register(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="fit mu_s, beta to flow curves (local / steady / transient losses)")
    p.add_argument("--runs", required=True, help="runs.csv (angle_deg,h_over_d,d_m,u_top_m_s,u_top_std_m_s,phi,steady)")
    p.add_argument("--local", help="local.csv (run,z_over_d,I,mu,phi)")
    p.add_argument("--timeseries", nargs="+", default=[], help="DEM RUN/timeseries.csv of start/stop ramps "
                   "(result.json beside each gives the protocol, rate and h)")
    p.add_argument("--loss", default="steady", help="local, steady, transient or a comma list (default steady)")
    p.add_argument("--fit-phi", action="store_true", help="also fit one solid fraction phi")
    p.add_argument("--d", type=float, default=None, help="grain diameter [m] where a table gives none (default 7.5e-4)")
    p.add_argument("--phi", type=float, default=None, help="solid fraction where a table gives none (default 0.52)")
    p.add_argument("--rho", type=float, default=2500.0, help="grain density [kg/m^3]")
    p.add_argument("--n-cells", type=int, default=32, help="grid cells of the transient solves (default 32)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_calibrate)


def _read_series(path, material, d_default):
    from .io import read_csv

    if not os.path.isfile(path):
        raise ValueError(f"timeseries: {path}: no such file")
    res_path = os.path.join(os.path.dirname(path), "result.json")
    if not os.path.isfile(res_path):
        raise ValueError(f"timeseries: {res_path}: no result.json beside the series (protocol, rate, h)")
    with open(res_path) as f:
        try:
            meta = json.load(f)
        except json.JSONDecodeError:
            raise ValueError(f"timeseries: {res_path}: not valid JSON") from None
    par = meta.get("parameters", {})
    prot = par.get("protocol")
    if prot not in ("start", "stop"):
        raise ValueError(f"timeseries: {res_path}: protocol must be start or stop, got {prot!r}")
    rate = par.get("rate_deg_s")
    if not isinstance(rate, (int, float)) or not rate > 0:
        raise ValueError(f"timeseries: {res_path}: rate_deg_s must be > 0, got {rate!r}")
    pm = meta.get("packing_meta", {})
    h = pm.get("h", par.get("h_over_d"))
    if not isinstance(h, (int, float)) or not h > 0:
        raise ValueError(f"timeseries: {res_path}: no layer thickness h (packing_meta.h, in d)")
    d = float(pm.get("material", {}).get("d", d_default))
    phi = pm.get("material", {}).get("phi")
    cols = read_csv(path)
    pick = lambda *names: next((cols[n] for n in names if n in cols), None)  # noqa: E731
    t, th, u = pick("t_s", "t"), pick("theta_deg", "theta"), pick("u_top_m_s", "u_top")
    if t is None or th is None or u is None:
        raise ValueError(f"timeseries: {path}: needs columns t_s (or t), theta_deg (or theta), u_top_m_s (or u_top)")
    if t.dtype == object or u.dtype == object or th.dtype == object or len(t) < 2:
        raise ValueError(f"timeseries: {path}: needs at least 2 numeric rows")
    sign = 1.0 if prot == "start" else -1.0
    theta0 = float(th[0] - sign * rate * t[0])
    s = dict(t_s=t, u_top_m_s=u, h_m=float(h) * d, protocol=prot, rate_deg_s=float(rate), theta0_deg=theta0, d_m=d)
    if isinstance(phi, (int, float)) and 0 < phi < 1:
        s["phi"] = float(phi)
    return s


def cmd_calibrate(args) -> int:
    from ._checks import check_positive, check_range

    losses = [s.strip() for s in str(args.loss).split(",") if s.strip()]
    from .calibrate import LOSSES

    bad = [s for s in losses if s not in LOSSES]
    if not losses or bad:
        raise ValueError(f"loss must be local, steady, transient or a comma list of them; got {args.loss!r}")
    fit = ("mu_s", "beta", "phi") if args.fit_phi else ("mu_s", "beta")
    if args.d is not None:
        check_positive("d", args.d, "m")
    if args.phi is not None:
        check_range("phi", args.phi, 0.0, 1.0)
    check_positive("rho", args.rho, "kg/m^3")
    check_range("n_cells", args.n_cells, 3, 4097)
    if "local" in losses and not args.local:
        raise ValueError("loss local needs --local local.csv")
    if "transient" in losses and not args.timeseries:
        raise ValueError("loss transient needs --timeseries RUN/timeseries.csv")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"out: {args.out!r} exists and is not a directory")
    from .cli import _prepare_out, _x64
    from .params import Material
    from .tables import read_local, read_runs

    d0 = args.d if args.d is not None else Material().d
    phi0 = args.phi if args.phi is not None else Material().phi
    n = len(fit)
    runs = read_runs(args.runs, min_points=n if "steady" in losses else 1)
    local = read_local(args.local, min_points=n if "local" in losses else 1) if args.local else None
    material = Material(rho=args.rho, d=d0, phi=phi0)
    series = [_read_series(p, material, d0) for p in args.timeseries] if "transient" in losses else []
    _x64()
    from .calibrate import calibrate
    from .continuum.ramps import SolverOptions

    rows = np.flatnonzero(runs["flowing"])
    d_row = np.where(np.isfinite(runs["d_m"]), runs["d_m"], d0)[rows]
    phi_row = np.where(np.isfinite(runs["phi"]), runs["phi"], phi0)[rows]
    std = runs["u_top_std_m_s"][rows]
    steady = dict(angle_deg=runs["angle_deg"][rows], h_m=runs["h_over_d"][rows] * d_row,
                  u_top_m_s=runs["u_top_m_s"][rows],
                  d_m=d_row, phi=phi_row, sigma=std)
    loc = None
    if local is not None:
        v = local["valid"]
        loc = dict(I=local["I"][v], mu=local["mu"][v])
    t0 = time.perf_counter()
    res = calibrate(local=loc if "local" in losses else None, steady=steady if "steady" in losses else None,
                    transient=series or None, fit=fit, material=material,
                    options=SolverOptions(n_cells=int(args.n_cells)))
    wall = time.perf_counter() - t0
    _prepare_out(args.out)
    from .io import write_json

    out = dict(mu_s=res.mu_s, beta=res.beta, mu_s_stderr=res.stderr["mu_s"], beta_stderr=res.stderr["beta"],
               loss=res.loss, iterations=res.iterations, converged=res.converged, losses=losses,
               n_points=res.n_points, warnings=res.warnings, wall_s=wall,
               data=dict(runs=os.path.abspath(args.runs), runs_rows_used=rows.tolist(),
                         runs_rows_total=int(len(runs["flowing"])),
                         local=os.path.abspath(args.local) if args.local else None,
                         local_bins_used=int(local["valid"].sum()) if local is not None and "local" in losses else 0,
                         timeseries=[os.path.abspath(p) for p in args.timeseries] if series else []))
    if args.fit_phi:
        out.update(phi=res.phi, phi_stderr=res.stderr["phi"])
    write_json(os.path.join(args.out, "calibration.json"), out)
    figure(res, steady, loc, os.path.join(args.out, "calibration.png"))
    print(f"mu_s = {res.mu_s:.5g} +- {res.stderr['mu_s']:.2g}, beta = {res.beta:.5g} +- {res.stderr['beta']:.2g} "
          f"({', '.join(losses)}; {res.iterations} iterations, {wall:.1f} s); wrote calibration.json, "
          f"calibration.png to {args.out}")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0


def figure(res, steady, local, path) -> None:
    """mu against I with mu_s + beta I; u_top against angle per thickness with eq 6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .calibrate import steady_model
    from .io import atomic_write

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    if local is not None and len(local["I"]):
        ax.plot(local["I"], local["mu"], ".", ms=3, color="0.5", label="data")
        ii = np.linspace(0, float(np.max(local["I"])), 50)
        ax.plot(ii, res.mu_s + res.beta * ii, "r-", label=f"{res.mu_s:.3f} + {res.beta:.3f} I")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no local (I, mu) data", ha="center", transform=ax.transAxes)
    ax.set_xlabel("I")
    ax.set_ylabel("mu")
    ax = axes[1]
    hd = np.round(steady["h_m"] / steady["d_m"], 6)
    params = dict(mu_s=res.mu_s, beta=res.beta)
    if "phi" in res.values:
        params["phi"] = res.phi
    for i, h in enumerate(sorted(set(hd.tolist()))):
        s = hd == h
        c = plt.cm.viridis(i / max(1, len(set(hd.tolist())) - 1) * 0.85)
        ax.plot(steady["angle_deg"][s], steady["u_top_m_s"][s], "o", color=c, label=f"h = {h:g} d")
        a = np.linspace(steady["angle_deg"][s].min() - 1, steady["angle_deg"][s].max() + 1, 60)
        dd, ph = float(steady["d_m"][s][0]), float(steady["phi"][s][0])
        u = np.asarray(steady_model(params, np.deg2rad(a), h * dd, dd, ph))
        ax.plot(a, u, "-", color=c)
    ax.set_xlabel("angle [deg]")
    ax.set_ylabel("u_top [m/s]")
    ax.legend(fontsize=8)
    ax.set_title("lines: eq 6 with the fitted mu_s, beta", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
