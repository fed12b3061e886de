"""``granular-jax debias --data angles.csv --out DIR``: inertia-corrected angles of repose.

Fits mu_s and beta (optionally phi) so that the continuum's theta_start / theta_stop at each
row's protocol match the measured angles, and writes DIR/debias.json, DIR/debias.csv and
DIR/debias.png (measured angles against h per rate with the fitted transient and
quasi-static curves). Everything is validated before anything is written.
"""

from __future__ import annotations

import os
import time


def register(subparsers) -> None:
    p = subparsers.add_parser("debias",
                              help="infer mu_s, beta and the inertia-free angle from measured start/stop angles")
    p.add_argument("--data", required=True, help="angles.csv: h_m (or h_over_d,d_m), rate_deg_s, protocol, theta_deg, "
                   "u_t_m_s (start rows); optional theta_std_deg, phi, theta0_deg")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--fit-phi", action="store_true", help="also fit phi (degenerate with beta in these data)")
    p.add_argument("--rho", type=float, default=2500.0, help="grain density [kg/m^3]")
    p.add_argument("--n-cells", type=int, default=64, help="grid cells of the transient solves (default 64)")
    p.add_argument("--no-figure", action="store_true", help="skip the figure (it needs extra solves)")
    p.set_defaults(func=cmd_debias)


def cmd_debias(args) -> int:
    from ._checks import check_positive, check_range

    check_positive("rho", args.rho, "kg/m^3")
    check_range("n_cells", args.n_cells, 3, 4097)
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"out: {args.out!r} exists and is not a directory")
    from .debias import read_angles

    m = read_angles(args.data)
    fit = ("mu_s", "beta", "phi") if args.fit_phi else ("mu_s", "beta")
    if len(m["theta_deg"]) < len(fit):
        raise ValueError(f"{args.data}: {len(m['theta_deg'])} measurement(s), fewer than the {len(fit)} parameters")
    from .cli import _prepare_out, _x64

    _x64()
    from .continuum.ramps import SolverOptions
    from .debias import debias, figure, table
    from .io import write_csv, write_json
    from .params import Material

    t0 = time.perf_counter()
    res = debias(m, fit=fit, material=Material(rho=args.rho), options=SolverOptions(n_cells=int(args.n_cells)))
    wall = time.perf_counter() - t0
    _prepare_out(args.out)
    out = res.summary()
    out.update(data=os.path.abspath(args.data), wall_s=wall, n_cells=int(args.n_cells))
    write_json(os.path.join(args.out, "debias.json"), out)
    write_csv(os.path.join(args.out, "debias.csv"), table(res))
    written = ["debias.json", "debias.csv"]
    if not args.no_figure:
        figure(res, os.path.join(args.out, "debias.png"))
        written.append("debias.png")
    print(f"mu_s = {res.mu_s:.5g} +- {res.mu_s_stderr:.2g}, beta = {res.beta:.5g} +- {res.beta_stderr:.2g}, "
          f"arctan(mu_s) = {res.theta_repose_deg:.3f} +- {res.theta_repose_stderr_deg:.3f} deg "
          f"({len(m['theta_deg'])} measurements, {res.fit.iterations} iterations, {wall:.1f} s); "
          f"wrote {', '.join(written)} to {args.out}")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0
