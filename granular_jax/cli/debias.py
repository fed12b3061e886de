"""``granular-jax debias --data angles.csv --out DIR``: inertia-corrected angles of repose.

Fits mu_s and beta (optionally phi) so that the continuum's theta_start / theta_stop at each
row's protocol match the measured angles, and writes DIR/debias.json, DIR/debias.csv and
DIR/debias.png (measured angles against h per rate with the fitted transient and
quasi-static curves). Everything is validated before anything is written.
"""

from __future__ import annotations

import os
import time

from .. import tables
from ..io import write_csv
from .common import add_material, check_n_cells, check_out, enable_x64, material, prepare_out


def register(subparsers) -> None:
    p = subparsers.add_parser("debias",
                              help="infer mu_s, beta and the inertia-free angle from measured start/stop angles")
    p.add_argument("--data", required=True, help="angles.csv: h_m (or h_over_d,d_m), rate_deg_s, protocol, theta_deg, "
                   "u_t_m_s (start rows); optional theta_std_deg, phi, theta0_deg (granular_jax.tables.ANGLES)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--fit-phi", action="store_true", help="also fit phi (degenerate with beta in these data)")
    add_material(p, rheology=False, grain=False)  # d and phi come from the table (per row)
    p.add_argument("--n-cells", type=int, default=64, help="grid cells of the transient solves (default 64)")
    p.add_argument("--no-figure", action="store_true", help="skip the figure (it needs extra solves)")
    p.set_defaults(func=cmd_debias)


def cmd_debias(args) -> int:
    _, mat = material(args)
    n_cells = check_n_cells(args.n_cells)
    check_out(args.out)
    m = tables.read_angles(args.data)
    fit = ("mu_s", "beta", "phi") if args.fit_phi else ("mu_s", "beta")
    if len(m["theta_deg"]) < len(fit):
        raise ValueError(f"{args.data}: {len(m['theta_deg'])} measurement(s), fewer than the {len(fit)} parameters")
    enable_x64()
    from ..continuum.ramps import SolverOptions
    from ..debias import debias, table
    from ..plotting import debias_figure

    t0 = time.perf_counter()
    res = debias(m, fit=fit, material=mat, options=SolverOptions(n_cells=n_cells))
    wall = time.perf_counter() - t0
    prepare_out(args.out)
    out = res.summary()
    out.update(data=os.path.abspath(args.data), wall_s=wall, n_cells=n_cells)
    tables.write_debias(os.path.join(args.out, "debias.json"), out)
    write_csv(os.path.join(args.out, "debias.csv"), table(res))
    written = ["debias.json", "debias.csv"]
    if not args.no_figure:
        debias_figure(res, os.path.join(args.out, "debias.png"))
        written.append("debias.png")
    print(f"mu_s = {res.mu_s:.5g} +- {res.mu_s_stderr:.2g}, beta = {res.beta:.5g} +- {res.beta_stderr:.2g}, "
          f"arctan(mu_s) = {res.theta_repose_deg:.3f} +- {res.theta_repose_stderr_deg:.3f} deg "
          f"({len(m['theta_deg'])} measurements, {res.fit.iterations} iterations, {wall:.1f} s); "
          f"wrote {', '.join(written)} to {args.out}")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0
