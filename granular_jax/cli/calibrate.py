"""``granular-jax calibrate``: fit mu_s, beta (optionally phi) to flow-curve tables.

    granular-jax calibrate --runs runs.csv [--local local.csv]
        [--timeseries RUN/timeseries.csv ...] --loss local|steady|transient[,...] --out CAL

Writes CAL/calibration.json (mu_s, beta, mu_s_stderr, beta_stderr, loss, iterations, data)
and CAL/calibration.png (:func:`granular_jax.plotting.calibration_figure`). Every input is
read through :mod:`granular_jax.tables` and validated before anything is written.
"""

from __future__ import annotations

import os
import time

from .. import tables
from .common import add_material, check_n_cells, check_out, enable_x64, material, prepare_out


def register(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="fit mu_s, beta to flow curves (local / steady / transient losses)")
    p.add_argument("--runs", required=True, help="runs.csv (" + ",".join(tables.RUNS_COLUMNS) + ")")
    p.add_argument("--local", help="local.csv (" + ",".join(tables.LOCAL_COLUMNS) + ")")
    p.add_argument("--timeseries", nargs="+", default=[], help="DEM RUN/timeseries.csv of start/stop ramps "
                   "(result.json beside each gives the protocol, rate and h)")
    p.add_argument("--loss", default="steady", help="local, steady, transient or a comma list (default steady)")
    p.add_argument("--fit-phi", action="store_true", help="also fit one solid fraction phi")
    add_material(p, rheology=False, table_defaults=True)
    p.add_argument("--n-cells", type=int, default=32, help="grid cells of the transient solves (default 32)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_calibrate)


def read_series(path: str, d_default: float = tables.D_DEFAULT) -> dict:
    """A DEM run's ``timeseries.csv`` and the ``result.json`` beside it (protocol, rate, h, d,
    phi) as a series of :func:`granular_jax.calibrate.transient_term`. The ramp's initial angle
    is the series' own: theta0 = theta(t_0) -/+ rate t_0."""
    series = tables.read_timeseries(path)
    res_path = os.path.join(os.path.dirname(path), "result.json")
    if not os.path.isfile(res_path):
        raise ValueError(f"timeseries: {res_path}: no result.json beside the series (protocol, rate, h)")
    res = tables.read_result(res_path)
    par = res["parameters"]
    prot = par.get("protocol")
    if prot not in ("start", "stop"):
        raise ValueError(f"{res_path}: parameters.protocol must be start or stop, got {prot!r}")
    rate = par.get("rate_deg_s")
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not rate > 0:
        raise ValueError(f"{res_path}: parameters.rate_deg_s must be > 0, got {rate!r}")
    pm = res.get("packing_meta") or {}
    h = pm.get("h", par.get("h_over_d"))
    if not isinstance(h, (int, float)) or isinstance(h, bool) or not h > 0:
        raise ValueError(f"{res_path}: no layer thickness h (packing_meta.h, in d)")
    grains = pm.get("material") or {}
    d = float(grains.get("d", d_default))
    phi = grains.get("phi")
    t, theta = series["t_s"], series["theta_deg"]
    sign = 1.0 if prot == "start" else -1.0
    s = dict(t_s=t, u_top_m_s=series["u_top_m_s"], h_m=float(h) * d, protocol=prot, rate_deg_s=float(rate),
             theta0_deg=float(theta[0] - sign * rate * t[0]), d_m=d)
    if isinstance(phi, (int, float)) and 0 < phi < 1:
        s["phi"] = float(phi)
    return s


def cmd_calibrate(args) -> int:
    from ..calibrate import LOSSES

    losses = [s.strip() for s in str(args.loss).split(",") if s.strip()]
    bad = [s for s in losses if s not in LOSSES]
    if not losses or bad:
        raise ValueError(f"loss must be local, steady, transient or a comma list of them; got {args.loss!r}")
    fit = ("mu_s", "beta", "phi") if args.fit_phi else ("mu_s", "beta")
    _, mat = material(args)  # --d, --phi: where a table gives none
    n_cells = check_n_cells(args.n_cells)
    if "local" in losses and not args.local:
        raise ValueError("loss local needs --local local.csv")
    if "transient" in losses and not args.timeseries:
        raise ValueError("loss transient needs --timeseries RUN/timeseries.csv")
    check_out(args.out)
    n = len(fit)
    runs = tables.read_runs(args.runs, min_points=n if "steady" in losses else 1)
    local = tables.read_local(args.local, min_points=n if "local" in losses else 1) if args.local else None
    series = [read_series(p, mat.d) for p in args.timeseries] if "transient" in losses else []
    steady = tables.steady_data(runs, mat.d, mat.phi)
    loc = None
    if local is not None:
        v = local["valid"]
        loc = dict(I=local["I"][v], mu=local["mu"][v])
    enable_x64()
    from ..calibrate import calibrate
    from ..continuum.ramps import SolverOptions
    from ..plotting import calibration_figure

    t0 = time.perf_counter()
    res = calibrate(local=loc if "local" in losses else None, steady=steady if "steady" in losses else None,
                    transient=series or None, fit=fit, material=mat, options=SolverOptions(n_cells=n_cells))
    wall = time.perf_counter() - t0
    prepare_out(args.out)
    out = dict(mu_s=res.mu_s, beta=res.beta, mu_s_stderr=res.stderr["mu_s"], beta_stderr=res.stderr["beta"],
               loss=res.loss, iterations=res.iterations, converged=res.converged, losses=losses,
               n_points=res.n_points, warnings=res.warnings, wall_s=wall,
               data=dict(runs=os.path.abspath(args.runs), runs_rows_used=steady["rows"].tolist(),
                         runs_rows_total=int(len(runs["flowing"])),
                         local=os.path.abspath(args.local) if args.local else None,
                         local_bins_used=int(local["valid"].sum()) if local is not None and "local" in losses else 0,
                         timeseries=[os.path.abspath(p) for p in args.timeseries] if series else []))
    if args.fit_phi:
        out.update(phi=res.phi, phi_stderr=res.stderr["phi"])
    tables.write_calibration(os.path.join(args.out, "calibration.json"), out)
    calibration_figure(res, steady, loc, os.path.join(args.out, "calibration.png"))
    print(f"mu_s = {res.mu_s:.5g} +- {res.stderr['mu_s']:.2g}, beta = {res.beta:.5g} +- {res.stderr['beta']:.2g} "
          f"({', '.join(losses)}; {res.iterations} iterations, {wall:.1f} s); wrote calibration.json, "
          f"calibration.png to {args.out}")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0

