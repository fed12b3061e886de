"""``granular-jax debias --data angles.csv --out DIR``: inertia-corrected angles of repose.

Fits mu_s and beta (optionally phi) so that the continuum's theta_start / theta_stop at each
row's protocol match the measured angles, and writes DIR/debias.json, DIR/debias.csv and
DIR/debias.png (measured angles against h per rate with the fitted transient and
quasi-static curves). Everything is validated before anything is written.

``--model local|nonlocal|both``: the mu(I) model, the nonlocal granular fluidity model (fits A
too; ``--t0``, ``--g-min`` fixed) or both; every model reports chi^2, AIC and BIC (in debias.json
under ``models``, the lower-BIC one on top; debias.csv gets a ``model`` column). The figure shows
the local fit.
"""

from __future__ import annotations

import os
import time

from .. import tables
from ..io import write_csv
from ..rheology import Nonlocal
from .common import add_material, check_n_cells, check_out, enable_x64, material, prepare_out


def start_values(args) -> dict:
    """x0 of the fit from ``--mu-s0``, ``--beta0`` (None: the command's default), checked against
    the parameters' ranges."""
    from ..fitting import check_start  # the solver stack loads only for the command that runs

    x0 = {k: v for k, v in (("mu_s", args.mu_s0), ("beta", args.beta0)) if v is not None}
    return check_start(x0, "start value (--mu-s0, --beta0)")


def start_value_message(path: str, e, bad=()) -> str:
    """One line for a fit whose model is not finite at its start (``e``: a
    :class:`granular_jax.fitting.StartValueError`): the file, its rows ``bad`` (0-based data rows)
    and the start-value flags."""
    at = ", ".join(f"{k} = {v:.4g}" for k, v in e.values.items())
    bad = sorted({int(i) for i in bad})
    where = f"row(s) {', '.join(str(i + 1) for i in bad[:8])}{' ...' if len(bad) > 8 else ''}: " if bad else ""
    return (f"{path}: {where}the model is not finite at the start values {at}: give other start values "
            "(--mu-s0, --beta0) or leave those rows out")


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
    p.add_argument("--mu-s0", type=float, default=None, help="start value of mu_s for the fit (default: between "
                   "the table's start and stop angles, tan of their midpoint)")
    p.add_argument("--beta0", type=float, default=None, help="start value of beta for the fit (default 0.9)")
    p.add_argument("--model", choices=("local", "nonlocal", "both"), default="local",
                   help="mu(I), nonlocal granular fluidity (fits A too) or both, compared by AIC / BIC")
    r = Nonlocal()
    p.add_argument("--A", type=float, default=r.A, help=f"NGF starting amplitude A (default {r.A})")
    p.add_argument("--t0", type=float, default=r.t0, help=f"NGF fluidity time scale [s], fixed (default {r.t0})")
    p.add_argument("--g-min", type=float, default=r.g_min, help=f"NGF fluidity floor [1/s], fixed (default {r.g_min})")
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
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..continuum.ramps import SolverOptions
    from ..debias import debias, table
    from ..fitting import StartValueError
    from ..plotting import debias_figure

    x0 = start_values(args)
    models = ("local", "nonlocal") if args.model == "both" else (args.model,)
    ngf = Nonlocal(A=args.A, t0=args.t0, g_min=args.g_min).validate()
    if "nonlocal" in models and (m["is_stop"] & ~(m["u_t_m_s"] > 0)).any():
        raise ValueError("u_t_m_s of stop rows must be > 0 m/s with --model nonlocal (NGF arrest is asymptotic)")
    t0 = time.perf_counter()
    try:
        results = {k: debias(m, fit=fit, x0=x0, material=mat, options=SolverOptions(n_cells=n_cells), model=k,
                             nonlocal_rheology=ngf) for k in models}
    except StartValueError as e:
        raise ValueError(start_value_message(args.data, e, e.rows.get("angles", []))) from None
    wall = time.perf_counter() - t0
    best = min(results, key=lambda k: results[k].bic)
    prepare_out(args.out)
    out = results[best].summary()
    out.update(data=os.path.abspath(args.data), wall_s=wall, n_cells=n_cells, preferred_by_bic=best,
               models={k: r.summary() for k, r in results.items()})
    tables.write_debias(os.path.join(args.out, "debias.json"), out)
    rows = [dict(model=k, **row) for k, r in results.items() for row in table(r)]
    write_csv(os.path.join(args.out, "debias.csv"), rows)
    written = ["debias.json", "debias.csv"]
    if not args.no_figure and "local" in results:
        debias_figure(results["local"], os.path.join(args.out, "debias.png"))
        written.append("debias.png")
    for k, res in results.items():
        extra = f", A = {res.fit.values['A']:.4g} +- {res.fit.stderr['A']:.2g}" if "A" in res.fit.names else ""
        print(f"{k}: mu_s = {res.mu_s:.5g} +- {res.mu_s_stderr:.2g}, beta = {res.beta:.5g} +- {res.beta_stderr:.2g}"
              f"{extra}, arctan(mu_s) = {res.theta_repose_deg:.3f} +- {res.theta_repose_stderr_deg:.3f} deg; "
              f"chi2 = {res.chi2:.4g}, AIC = {res.aic:.4g}, BIC = {res.bic:.4g}")
        for w in res.warnings:
            print(f"warning ({k}): {w}")
    print(f"{len(m['theta_deg'])} measurements, {wall:.1f} s; lower BIC: {best}; "
          f"wrote {', '.join(written)} to {args.out}")
    return 0
