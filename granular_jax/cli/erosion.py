"""``granular-jax erosion``: the laboratory protocol on an open chute (paper Section III, Figs 5-6).

The depth-averaged open chute (:mod:`granular_jax.continuum.erosion`; basal friction mu(I), or
``--friction pouliquen``: :class:`granular_jax.rheology.PouliquenForterre`) filled to h_start
at 14.3 deg, tilted at each rate until the camera sees u_t (and on for ``--reaction-s``), held
until the camera's surface velocity falls below u_stop; ``--repeat N`` runs N times, each from
the previous deposit and held angle. Writes DIR/erosion.csv (one row per run, :data:`tables.EROSION`),
DIR/erosion.nc (h(x, t) and u_s(x, t) of every run), DIR/figure6.png and, with ``--history``,
DIR/erosion_history.png (Fig. 5c for one run). Everything is validated before any solve; bad
input writes nothing.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .. import tables
from .._checks import check_bounds, check_nonnegative, check_positive, check_range, parse_numbers
from ..io import write_netcdf
from .common import add_material, check_out, enable_x64, material, numbers, prepare_out
from ..rheology import PouliquenForterre
from .continuum import H_RANGE, RATE_RANGE, UT_RANGE, _range_help, check_h, check_rate, check_ut

LENGTH_MAX_M = 10.0  # laboratory chutes are 1-5 m long (the paper's 1 m)

RATES_DEG_S = [0.1, 1.0]  # the paper's two rates (Section III.A)
PF_SOURCE = "glass beads of Pouliquen & Forterre, JFM 453, 2002"
# --flag -> the PouliquenForterre field it sets (errors name the flag)
PF_FLAGS = dict(zeta1="zeta1_deg", zeta2="zeta2_deg", zeta3="zeta3_deg", beta_pf="beta", L="L_m", gamma="gamma")
REPEAT_MAX = 100


def register(subparsers) -> None:
    p = subparsers.add_parser("erosion", help="open chute that erodes: theta_start, h_stop (paper Figs 5-6)")
    p.add_argument("--h-start", type=numbers("h_start"), default=parse_numbers("h_start", "10:40:10"),
                   help=f"layer thicknesses h_start / d (default 10:40:10; {_range_help(H_RANGE)})")
    p.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S),
                   help=f"tilt rates [deg/s] (0.1,1; {_range_help(RATE_RANGE)})")
    p.add_argument("--ut", type=numbers("u_t"), default=[0.05, 0.1],
                   help=f"detection thresholds [m/s] (0.05,0.1; {_range_help(UT_RANGE)})")
    p.add_argument("--u-stop", type=numbers("u_stop"), default=None,
                   help="end-of-run threshold(s) [m/s], each < every u_t: > 0 for --friction local (default 0.005), "
                        ">= 0 for pouliquen (default 0: the window at rest)")
    p.add_argument("--length", type=float, default=1.0,
                   help=f"chute length [m] (default 1.0; range (0, {LENGTH_MAX_M:g}] m: laboratory chutes are 1-5 m "
                        "long, the paper's 1 m)")
    p.add_argument("--camera", type=float, default=0.5,
                   help="camera window centre from the upper end [m] (0.5), inside the chute")
    p.add_argument("--window", type=float, default=0.1,
                   help="camera window width [m] (default 0.1), > 0 and at least one cell (length / n-cells) wide, "
                        "inside the chute")
    p.add_argument("--n-cells", type=int, default=200, help="cells along the chute (default 200; range [4, 100000])")
    p.add_argument("--outlet", choices=("free", "lip"), default="free",
                   help="lower end: free outflow (default) or a lip the grains fall off")
    p.add_argument("--theta0", type=float, default=14.3, help="filling angle [deg] (default 14.3, the paper's)")
    p.add_argument("--hold-max", type=float, default=600.0,
                   help="longest hold after detection [s] (default 600; drainage ends near 2 x_c / (3 u_stop))")
    p.add_argument("--history", nargs="?", const="auto", default=None, metavar="H,RATE,UT",
                   help="also draw erosion_history.png (Fig. 5c) for this run (default: the thickest layer at the "
                        "fastest rate and largest u_t)")
    pf = PouliquenForterre()
    p.add_argument("--friction", choices=("local", "pouliquen"), default="local",
                   help="basal friction: local mu(I) (--mu-s, --beta; the default) or pouliquen, the "
                        "Pouliquen-Forterre "
                        "law with h_stop(theta) of Edwards & Gray (JFM 762, 2015) (--zeta1 ... --gamma)")
    p.add_argument("--zeta1", type=float, default=pf.zeta1_deg,
                   help=f"pouliquen: zeta1 [deg], in (0, 80] (default {pf.zeta1_deg:g}, the {PF_SOURCE})")
    p.add_argument("--zeta2", type=float, default=pf.zeta2_deg,
                   help=f"pouliquen: zeta2 [deg], > zeta1 and <= 80 (default {pf.zeta2_deg:g}, {PF_SOURCE})")
    p.add_argument("--zeta3", type=float, default=pf.zeta3_deg,
                   help=f"pouliquen: zeta3 [deg], in [zeta1, zeta2] (default {pf.zeta3_deg:g}, {PF_SOURCE})")
    p.add_argument("--beta-pf", type=float, default=pf.beta,
                   help=f"pouliquen: flow-rule slope beta, in (0, 10] (default {pf.beta:g}, {PF_SOURCE})")
    p.add_argument("--L", type=float, default=pf.L_m,
                   help=f"pouliquen: flow-rule length L [m], in (0, 1] (default {pf.L_m:g}, {PF_SOURCE})")
    p.add_argument("--gamma", type=float, default=pf.gamma,
                   help="pouliquen: flow-rule offset gamma (Edwards et al. 2017), in [0, 10] (default 0, Edwards & "
                        "Gray 2015)")
    p.add_argument("--reaction-s", type=float, default=0.0,
                   help="reaction time [s], >= 0 and <= 10: the ramp tilts on this long after the camera sees u_t, "
                        "then "
                        "the angle is held (default 0; the paper estimates 0.25 s)")
    p.add_argument("--repeat", type=int, default=1,
                   help=f"runs per sequence, in [1, {REPEAT_MAX}]: run k ramps again from run k-1's deposit and held "
                        "angle (default 1)")
    p.add_argument("--out", default="results", help="output directory (default results/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_material(p)
    p.set_defaults(func=cmd_erosion)


def _history_choice(spec, args):
    """The (h, rate, ut) of the --history run, checked against the grid."""
    if spec == "auto":
        return max(args.h_start), max(args.rate), max(args.ut)
    vals = parse_numbers("history", spec)
    if len(vals) != 3:
        raise ValueError(f"history must be H,RATE,UT (three numbers), got {spec!r}")
    for name, v, grid in zip(("h_start", "rate", "u_t"), vals, (args.h_start, args.rate, args.ut)):
        if not any(np.isclose(v, g) for g in grid):
            raise ValueError(f"history: {name} = {v:g} is not in the grid ({', '.join(f'{g:g}' for g in grid)})")
    return tuple(vals)


def pouliquen(args) -> PouliquenForterre:
    """The checked law of the --zeta1 ... --gamma flags; a bad one is a ValueError naming its flag."""
    law = PouliquenForterre(**{field: float(getattr(args, flag)) for flag, field in PF_FLAGS.items()})
    try:
        return law.validate()
    except ValueError as e:
        msg = str(e)
        for flag, field in PF_FLAGS.items():
            if msg.startswith(field + " "):
                msg = flag + msg[len(field):]
                break
        for flag, field in PF_FLAGS.items():
            msg = msg.replace(f"{field} =", f"{flag} =").replace(f"[{field},", f"[{flag},").replace(f" {field}]",
                                                                                                  f" {flag}]")
        raise ValueError(msg) from None


def cmd_erosion(args) -> int:
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..continuum.erosion import ChuteGeometry, ChuteOptions, erosion_dataset, erosion_sweep
    from ..plotting import erosion_history_figure, figure6

    rheology, mat = material(args)
    if args.friction == "pouliquen":
        rheology = pouliquen(args)
    if args.u_stop is None:
        args.u_stop = [0.0 if args.friction == "pouliquen" else 0.005]
    check_h("h_start", args.h_start)
    check_rate(args.rate)
    check_ut(args.ut)
    if args.friction == "pouliquen":
        check_nonnegative("u_stop", args.u_stop, "m/s")
    else:
        check_positive("u_stop", args.u_stop, "m/s (0 only with --friction pouliquen)")
    check_bounds("reaction_s", args.reaction_s, None, 10.0, "s", "a human or camera reaction, the paper's 0.25 s",
                 floor="nonnegative")
    check_range("repeat", args.repeat, 1, REPEAT_MAX, open_=False)
    check_bounds("length", args.length, None, LENGTH_MAX_M, "m", "laboratory chutes are 1-5 m long, the paper's 1 m")
    check_positive("window", args.window, "m (the camera must see part of the chute)")
    check_range("n_cells", args.n_cells, 3, 100001)
    if args.window < args.length / args.n_cells:
        raise ValueError(f"window must be >= one cell, length / n_cells = {args.length / args.n_cells:.3g} m (the "
                         f"camera averages whole cells), got {args.window:g}")
    for ut in args.ut:
        for us in args.u_stop:
            if us >= ut:
                raise ValueError(f"u_stop must be < u_t (the run ends when the flow slows), got u_stop = {us:g} "
                                 f">= u_t = {ut:g} m/s")
    geometry = ChuteGeometry(length_m=args.length, camera_m=args.camera, window_m=args.window,
                             n_cells=args.n_cells, outlet=args.outlet)  # raises ValueError naming the flag
    check_range("theta0", args.theta0, 0.0, 90.0, "deg")
    check_positive("hold_max", args.hold_max, "s")
    options = ChuteOptions(t_hold_max_s=float(args.hold_max))
    pick = _history_choice(args.history, args) if args.history else None
    check_out(args.out)
    enable_x64()
    t0 = time.perf_counter()
    rows, hist = erosion_sweep(args.h_start, args.rate, args.ut, args.u_stop, rheology, mat, geometry, options,
                               theta0_deg=args.theta0, progress=None if not args.quiet else False,
                               reaction_s=float(args.reaction_s), n_repeat=int(args.repeat))
    n = len(rows["h_start_over_d"])
    ds = erosion_dataset(rows, hist)
    prepare_out(args.out)
    tables.write_erosion(os.path.join(args.out, "erosion.csv"), rows)
    write_netcdf(os.path.join(args.out, "erosion.nc"), ds)
    first = rows["repeat"] == 0  # the figure: the first run of each sequence
    figure6({k: np.asarray(v)[first] for k, v in rows.items()}, os.path.join(args.out, "figure6.png"))
    written = ["erosion.csv", "erosion.nc", "figure6.png"]
    if pick is not None:
        i = int(np.flatnonzero(np.isclose(rows["h_start_over_d"], pick[0]) & np.isclose(rows["rate_deg_s"], pick[1])
                               & np.isclose(rows["u_t_m_s"], pick[2]) & first)[0])
        one = {k: v[i] for k, v in hist.items() if k != "x_m"}
        one["x_m"] = hist["x_m"]
        erosion_history_figure(one, {k: v[i] for k, v in rows.items()}, os.path.join(args.out, "erosion_history.png"))
        written.append("erosion_history.png")
    print(f"{n} runs in {time.perf_counter() - t0:.1f} s; wrote {', '.join(written)} to {args.out}")
    missed = int((~rows["detected"]).sum())
    if missed:
        print(f"warning: {missed} runs never reached u_t at the camera before the window drained "
              f"(empty theta_start_deg, detected=false)")
    return 0
