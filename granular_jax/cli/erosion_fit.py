"""``granular-jax erosion-fit``: lab runs of the open chute in, the friction law's parameters out.

    granular-jax erosion-fit --data runs.csv --friction local|pouliquen --out DIR
        [--length 1 --camera 0.5 --window 0.1 --n-cells 200 --outlet free --hold-max 600]
        [--u-stop U --theta0 14.3] [--mu-s0 --beta0 | --zeta1 --zeta2 --zeta3 --L --beta-pf --fit-beta]

Fits mu(I) (mu_s, beta) or Pouliquen-Forterre (zeta1, zeta2, zeta3, L; beta fixed or fitted) to
the measured (theta_start, h_stop) of each run (:mod:`granular_jax.continuum.erosion_fit`; the file's
schema: :data:`granular_jax.tables.LAB_RUNS`) on the chute the flags describe, and writes
DIR/fit.json (each parameter and its ``_stderr``, chi2, dof, p-value, warnings, the rows'
residuals and the inertia-free curves theta_start(h), h_stop(theta)), DIR/fit.csv (data and model
per run) and DIR/fit.png (the data as markers, the fitted model as lines). Everything is checked
before the fit; bad input writes nothing. A fit the law cannot make is printed as a warning
(and kept in fit.json), not hidden.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .. import tables
from .._checks import check_bounds, check_positive, check_range
from .common import N_CELLS_RANGE, check_out, enable_x64, prepare_out
from .erosion import LENGTH_MAX_M

U_STOP_DEFAULT = {"local": 0.005, "pouliquen": 0.0}  # m/s, where the file gives no u_stop_m_s


def register(subparsers) -> None:
    p = subparsers.add_parser("erosion-fit", help="fit the open chute's friction law to lab runs (theta_start, "
                              "h_stop per run)")
    p.add_argument("--data", required=True, help="runs.csv, one row per run: " + ", ".join(tables.LAB_RUNS_COLUMNS)
                   + ", h_start_m (or h_start_over_d with d_m), h_stop_m (or h_stop_over_d); optional "
                   "theta_start_std_deg and h_stop_std_m (or _over_d), reaction_s, u_stop_m_s, theta0_deg")
    p.add_argument("--friction", choices=("local", "pouliquen"), default="local",
                   help="mu(I) (fits mu_s, beta) or Pouliquen-Forterre (fits zeta1, zeta2, zeta3, L; beta with "
                        "--fit-beta)")
    p.add_argument("--out", required=True, help="output directory (fit.json, fit.csv, fit.png)")
    p.add_argument("--length", type=float, default=1.0, help=f"chute length [m] (default 1.0; (0, {LENGTH_MAX_M:g}])")
    p.add_argument("--camera", type=float, default=0.5, help="camera window centre from the upper end [m] (0.5)")
    p.add_argument("--window", type=float, default=0.1, help="camera window width [m] (0.1), at least one cell")
    p.add_argument("--n-cells", type=int, default=200, help="cells along the chute (default 200)")
    p.add_argument("--outlet", choices=("free", "lip"), default="free", help="lower end (default free)")
    p.add_argument("--hold-max", type=float, default=600.0, help="longest hold after detection [s] (default 600)")
    p.add_argument("--u-stop", type=float, default=None,
                   help="end-of-run threshold [m/s] where the file gives none (default 0.005 for local, 0: rest, "
                        "for pouliquen)")
    p.add_argument("--theta0", type=float, default=14.3, help="filling angle [deg] where the file gives none (14.3)")
    p.add_argument("--phi", type=float, default=None, help="solid fraction (default 0.52)")
    p.add_argument("--rho", type=float, default=None, help="grain density [kg/m^3] (default 2500)")
    p.add_argument("--mu-s0", type=float, default=None, help="local: start value of mu_s (default 0.274)")
    p.add_argument("--beta0", type=float, default=None, help="local: start value of beta (default 0.93)")
    p.add_argument("--zeta1", type=float, default=None, help="pouliquen: start zeta1 [deg] (default 21.0; glass "
                   "beads, Pouliquen & Forterre 2002 as Edwards & Gray 2015 use them)")
    p.add_argument("--zeta2", type=float, default=None, help="pouliquen: start zeta2 [deg] (default 30.7)")
    p.add_argument("--zeta3", type=float, default=None, help="pouliquen: start zeta3 [deg] (default 22.2)")
    p.add_argument("--L", type=float, default=None, help="pouliquen: start L [m] (default 0.65e-3)")
    p.add_argument("--beta-pf", type=float, default=None,
                   help="pouliquen: the flow rule's beta, fixed (start value with --fit-beta; default 0.136)")
    p.add_argument("--fit-beta", action="store_true", help="pouliquen: fit beta too")
    p.add_argument("--max-iter", type=int, default=30, help="Levenberg-Marquardt iterations at most (default 30)")
    p.set_defaults(func=cmd_erosion_fit)


def _check_flags(args):
    """Every flag, before any work (one-line ValueErrors naming the flag)."""
    local = args.friction == "local"
    for flag, v in (("zeta1", args.zeta1), ("zeta2", args.zeta2), ("zeta3", args.zeta3), ("L", args.L),
                    ("beta_pf", args.beta_pf)):
        if local and v is not None:
            raise ValueError(f"{flag} is a Pouliquen-Forterre parameter: give it with --friction pouliquen")
    if local and args.fit_beta:
        raise ValueError("fit-beta fits Pouliquen-Forterre's beta: with --friction local beta is always fitted")
    for flag, v in (("mu_s0", args.mu_s0), ("beta0", args.beta0)):
        if not local and v is not None:
            raise ValueError(f"{flag} is a mu(I) start value: give it with --friction local")
    check_bounds("length", args.length, None, LENGTH_MAX_M, "m", "laboratory chutes are 1-5 m long")
    check_positive("window", args.window, "m (the camera must see part of the chute)")
    check_range("n_cells", args.n_cells, *N_CELLS_RANGE)
    if args.window < args.length / args.n_cells:
        raise ValueError(f"window must be >= one cell, length / n_cells = {args.length / args.n_cells:.3g} m (the "
                         f"camera averages whole cells), got {args.window:g}")
    check_positive("hold_max", args.hold_max, "s")
    check_range("theta0", args.theta0, 0.0, 80.0, "deg")
    if args.u_stop is not None:
        if local:
            check_positive("u_stop", args.u_stop, "m/s (mu(I) never comes to rest: 0 only with --friction pouliquen)")
        else:
            check_bounds("u_stop", args.u_stop, None, 10.0, "m/s", "a velocity the camera reads", floor="nonnegative")
    check_range("max_iter", args.max_iter, 0, 1001)


def cmd_erosion_fit(args) -> int:
    from ..continuum.erosion import ChuteGeometry, ChuteOptions
    from ..continuum.erosion_fit import fit_figure, fit_runs, inertia_free_curves, law_spec, start_values
    from ..params import Material

    _check_flags(args)
    geometry = ChuteGeometry(length_m=args.length, camera_m=args.camera, window_m=args.window, n_cells=args.n_cells,
                             outlet=args.outlet)  # raises naming the flag
    options = ChuteOptions(t_hold_max_s=float(args.hold_max))
    m0 = Material()
    mat = Material(rho=m0.rho if args.rho is None else args.rho, phi=m0.phi if args.phi is None else args.phi)
    mat.validate()
    u_stop = U_STOP_DEFAULT[args.friction] if args.u_stop is None else args.u_stop
    if not os.path.isfile(args.data):
        raise ValueError(f"data: {args.data}: no such file")
    runs = tables.read_lab_runs(args.data, u_stop_default=u_stop, theta0_default=args.theta0)
    given = dict(mu_s=args.mu_s0, beta=args.beta0, zeta1_deg=args.zeta1, zeta2_deg=args.zeta2, zeta3_deg=args.zeta3,
                 L_m=args.L, beta_pf=args.beta_pf)
    law = law_spec(args.friction, args.fit_beta)
    start = {k: v for k, v in given.items() if v is not None}
    start_values(law, start)  # raises naming the parameter
    n = len(runs["rate_deg_s"])
    if 2 * n <= len(law.fitted):
        raise ValueError(f"data: {n} run(s) give {2 * n} residuals, not more than the {len(law.fitted)} parameters "
                         f"to fit ({', '.join(law.public)})")
    check_out(args.out)
    enable_x64()
    t0 = time.perf_counter()
    fit = fit_runs(runs, args.friction, material=mat, geometry=geometry, options=options, start=start,
                   fit_beta=args.fit_beta, max_iter=args.max_iter)
    d = fit.d_m
    h_over = runs["h_start_m"] / d
    h_grid = np.geomspace(max(1.0, 0.5 * h_over.min()), 2.0 * h_over.max(), 60)
    th_lo = float(np.min(runs["theta0_deg"]))
    th_grid = np.linspace(th_lo, float(np.max(runs["theta_start_deg"])) + 2.0, 80)
    curves = inertia_free_curves(fit, h_grid, th_grid, float(np.median(runs["u_t_m_s"])),
                                 float(np.median(runs["u_stop_m_s"])), mat)
    rows = dict(h_start_over_d=h_over, rate_deg_s=runs["rate_deg_s"], u_t_m_s=runs["u_t_m_s"],
                u_stop_m_s=runs["u_stop_m_s"], reaction_s=runs["reaction_s"], theta0_deg=runs["theta0_deg"],
                theta_start_deg=runs["theta_start_deg"], theta_start_model_deg=fit.theta_model_deg,
                residual_theta_start=fit.residual_theta, h_stop_over_d=runs["h_stop_m"] / d,
                h_stop_model_over_d=fit.h_stop_model_over_d, residual_h_stop=fit.residual_h,
                theta_std_deg=runs["theta_start_std_deg"], h_stop_std_over_d=runs["h_stop_std_m"] / d,
                d_m=np.full(n, d))
    summary = fit.summary()
    summary.update(data=os.path.abspath(args.data), n_runs=n, d_m=d, phi=float(mat.phi), rho=float(mat.rho),
                   geometry=dict(length_m=geometry.length_m, camera_m=geometry.camera_m, window_m=geometry.window_m,
                                 n_cells=geometry.n_cells, outlet=geometry.outlet, hold_max_s=options.t_hold_max_s),
                   inertia_free={k: [float(x) for x in v] for k, v in curves.items()},
                   inertia_free_thresholds=dict(u_t_m_s=float(np.median(runs["u_t_m_s"])),
                                                u_stop_m_s=float(np.median(runs["u_stop_m_s"]))))
    fig = fit_figure(fit, rows, curves)  # drawn before anything is written
    from ..io import atomic_write, write_csv, write_json

    prepare_out(args.out)
    write_csv(os.path.join(args.out, "fit.csv"), rows)
    write_json(os.path.join(args.out, "fit.json"), summary)
    atomic_write(os.path.join(args.out, "fit.png"),
                 lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight", format="png"))
    vals = ", ".join(f"{k} = {fit.values[k]:.4g} +- {fit.stderr[k]:.2g}" for k in fit.values)
    dof = fit.dof
    print(f"{args.friction}: {vals}; chi2/dof = {fit.chi2:.3g}/{dof} ({time.perf_counter() - t0:.1f} s); wrote "
          f"fit.json, fit.csv, fit.png to {args.out}")
    for w in fit.warnings:
        print(f"warning: {w}")
    return 0
