"""``granular-jax calibrate``: fit mu_s, beta (optionally phi) to flow-curve tables.

    granular-jax calibrate --runs runs.csv [--local local.csv]
        [--timeseries RUN/timeseries.csv ...] --loss local|steady|transient[,...] --out CAL
        [--rheology local|nonlocal|both [--A 0.48 --t0 1e-3 --g-min 1e-6 --fix-A]]

Writes CAL/calibration.json (mu_s, beta, mu_s_stderr, beta_stderr, loss, iterations, data)
and CAL/calibration.png (:func:`granular_jax.plotting.calibration_figure`). Every input is
read through :mod:`granular_jax.tables` and validated before anything is written.

``--rheology nonlocal`` fits the nonlocal granular fluidity model (mu_s, beta and A, A started
from ``--A``; ``--fix-A`` keeps it; ``--t0``, ``--g-min`` fixed) with the same losses (steady: the
steady NGF flow on ``--n-cells`` cells; transient: the NGF ramp solve); ``both`` fits each model.
calibration.json then has ``models`` (per model: parameters, standard errors, chi2, AIC, BIC) and
``preferred_by_bic``; its top level is the local fit when there is one (``compare --calibration``
reads it as mu(I) parameters), else the nonlocal one. The figure (eq 6 lines) is drawn from the
local fit only: ``--rheology nonlocal`` writes none.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .. import tables
from ..rheology import Nonlocal
from .common import add_material, check_n_cells, check_out, enable_x64, material, prepare_out
from .debias import start_value_message, start_values


def register(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="fit mu_s, beta to flow curves (local / steady / transient losses)")
    p.add_argument("--runs", required=True, help="runs.csv (" + ",".join(tables.RUNS_COLUMNS) + ")")
    p.add_argument("--local", help="local.csv (" + ",".join(tables.LOCAL_COLUMNS) + ")")
    p.add_argument("--timeseries", nargs="+", default=[], help="DEM RUN/timeseries.csv of start/stop ramps "
                   "(result.json beside each gives the protocol, rate and h)")
    p.add_argument("--loss", default="steady", help="local, steady, transient or a comma list (default steady)")
    p.add_argument("--fit-phi", action="store_true", help="also fit one solid fraction phi")
    p.add_argument("--mu-s0", type=float, default=None,
                   help="start value of mu_s for the fit (default: linear least squares on the local, else the "
                   "steady data)")
    p.add_argument("--beta0", type=float, default=None, help="start value of beta for the fit (default: as --mu-s0)")
    add_material(p, rheology=False, table_defaults=True)
    p.add_argument("--n-cells", type=int, default=32,
                   help="grid cells of the transient solves and of the steady NGF solves (default 32)")
    r = Nonlocal()
    p.add_argument("--rheology", choices=("local", "nonlocal", "both"), default="local",
                   help="mu(I), the nonlocal granular fluidity model (fits A too) or both, compared by AIC / BIC")
    p.add_argument("--A", type=float, default=r.A, help=f"NGF nonlocal amplitude: start value, or the value with "
                   f"--fix-A (default {r.A})")
    p.add_argument("--fix-A", action="store_true", help="keep A at --A (fit mu_s, beta only)")
    p.add_argument("--t0", type=float, default=r.t0, help=f"NGF fluidity time scale [s], fixed (default {r.t0})")
    p.add_argument("--g-min", type=float, default=r.g_min, help=f"NGF fluidity floor [1/s], fixed (default {r.g_min})")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_calibrate)


def cmd_calibrate(args) -> int:
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..calibrate import LOSSES, calibrate
    from ..continuum.ramps import SolverOptions
    from ..fitting import StartValueError
    from ..plotting import calibration_figure

    losses = [s.strip() for s in str(args.loss).split(",") if s.strip()]
    bad = [s for s in losses if s not in LOSSES]
    if not losses or bad:
        raise ValueError(f"loss must be local, steady, transient or a comma list of them; got {args.loss!r}")
    fit = ("mu_s", "beta", "phi") if args.fit_phi else ("mu_s", "beta")
    _, mat = material(args)  # --d, --phi: where a table gives none
    n_cells = check_n_cells(args.n_cells)
    models = ("local", "nonlocal") if args.rheology == "both" else (args.rheology,)
    ngf = None
    if "nonlocal" in models:
        ngf = Nonlocal(A=args.A, t0=args.t0, g_min=args.g_min).validate()
        if not args.fix_A and not args.A > 0:
            raise ValueError(f"A must be > 0 as the start of the fit (it is fitted on log A), got {args.A:g}; "
                             "--fix-A keeps it at A >= 0")
        if not args.fix_A and losses == ["local"]:
            raise ValueError("loss local alone does not constrain A (mu_s + beta I does not involve it): "
                             "add steady or transient, or --fix-A")
    if "local" in losses and not args.local:
        raise ValueError("loss local needs --local local.csv")
    if "transient" in losses and not args.timeseries:
        raise ValueError("loss transient needs --timeseries RUN/timeseries.csv")
    check_out(args.out)
    x0 = start_values(args)
    n = len(fit) + (1 if ngf is not None and not args.fix_A else 0)
    runs = tables.read_runs(args.runs, min_points=n if "steady" in losses else 1)
    local = tables.read_local(args.local, min_points=n if "local" in losses else 1) if args.local else None
    series = [tables.read_transient_series(p, mat.d) for p in args.timeseries] if "transient" in losses else []
    steady = tables.steady_data(runs, mat.d, mat.phi)
    loc = None
    if local is not None:
        v = local["valid"]
        loc = dict(I=local["I"][v], mu=local["mu"][v])
    enable_x64()
    t0 = time.perf_counter()
    results = {}
    for k in models:
        f = fit if k == "local" or args.fix_A else fit + ("A",)
        try:
            results[k] = calibrate(local=loc if "local" in losses else None,
                                   steady=steady if "steady" in losses else None, transient=series or None, fit=f,
                                   x0=x0, material=mat, options=SolverOptions(n_cells=n_cells), model=k,
                                   nonlocal_rheology=ngf or Nonlocal())
        except StartValueError as e:
            raise ValueError(_start_message(e, args, steady, local)) from None
    wall = time.perf_counter() - t0
    res = results[models[0]]  # the local fit when there is one
    best = min(results, key=lambda k: results[k].bic)
    prepare_out(args.out)
    out = dict(mu_s=res.mu_s, beta=res.beta, mu_s_stderr=res.stderr["mu_s"], beta_stderr=res.stderr["beta"],
               loss=res.loss, iterations=res.iterations, converged=res.converged, losses=losses,
               n_points=res.n_points, warnings=res.warnings, wall_s=wall, model=res.model, chi2=res.chi2,
               aic=res.aic, bic=res.bic,
               data=dict(runs=os.path.abspath(args.runs), runs_rows_used=steady["rows"].tolist(),
                         runs_rows_total=int(len(runs["flowing"])),
                         local=os.path.abspath(args.local) if args.local else None,
                         local_bins_used=int(local["valid"].sum()) if local is not None and "local" in losses else 0,
                         timeseries=[os.path.abspath(p) for p in args.timeseries] if series else []))
    if args.fit_phi:
        out.update(phi=res.phi, phi_stderr=res.stderr["phi"])
    if ngf is not None:
        out.update(models={k: r.summary() for k, r in results.items()}, preferred_by_bic=best)
        if res.model == "nonlocal":
            out.update({k: v for k, v in res.summary().items() if k in ("A", "A_stderr", "t0", "g_min", "A_fitted")})
    tables.write_calibration(os.path.join(args.out, "calibration.json"), out)
    written = ["calibration.json"]
    if "local" in results:
        calibration_figure(results["local"], steady, loc, os.path.join(args.out, "calibration.png"))
        written.append("calibration.png")
    for k, r in results.items():
        tag = f"{k}: " if ngf is not None else ""
        extra = ""
        if k == "nonlocal":
            A = r.rheology.A
            extra = f", A = {A:.5g} +- {r.stderr['A']:.2g}" if "A" in r.names else f", A = {A:.5g} (fixed)"
        ic = f"; chi2 = {r.chi2:.4g}, AIC = {r.aic:.4g}, BIC = {r.bic:.4g}" if ngf is not None else ""
        print(f"{tag}mu_s = {r.mu_s:.5g} +- {r.stderr['mu_s']:.2g}, beta = {r.beta:.5g} +- {r.stderr['beta']:.2g}"
              f"{extra} ({r.iterations} iterations){ic}")
        for w in r.warnings:
            print(f"warning{f' ({k})' if ngf is not None else ''}: {w}")
    pref = f"; lower BIC: {best}" if len(results) > 1 else ""
    print(f"{', '.join(losses)}; {wall:.1f} s{pref}; wrote {', '.join(written)} to {args.out}")
    return 0


def _start_message(e, args, steady, local) -> str:
    """The fit's StartValueError as one line naming the file whose rows are not finite."""
    for term, path, index in (("steady", args.runs, steady["rows"]),
                              ("local", args.local, None if local is None else np.flatnonzero(local["valid"]))):
        if e.rows.get(term):
            return start_value_message(path, e, np.asarray(index)[e.rows[term]])
    if e.rows.get("transient"):
        return start_value_message(", ".join(args.timeseries[i] for i in e.rows["transient"]), e)
    return start_value_message(args.runs, e)
