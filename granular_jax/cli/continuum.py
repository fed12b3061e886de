"""The continuum commands: ``sweep`` (paper Figs. 3 and 4), ``history`` (Fig. 2),
``quasi-static`` (eqs 7 and 9 as a table) and ``compare`` (DEM angles against the continuum).

Every command validates its input (and its output directory) before any solve and writes
nothing on bad input; :func:`granular_jax.cli.main` turns the ValueError into one line and
exit status 2.
"""

from __future__ import annotations

import os
import time

import numpy as np

from .. import tables
from .._checks import check_bounds, check_nonnegative, check_positive, check_range, parse_numbers
from ..io import write_csv, write_netcdf
from ..params import Material, Rheology
from ..protocol import STOP_U_DEM
from ..rheology import (
    NONLOCAL_RANGES,
    Nonlocal,
    critical_thickness,
    critical_thickness_deg_reading,
    theta_start_qs,
    theta_stop_qs,
)
from .common import add_material, check_n_cells, check_out, check_work, enable_x64, material, numbers, prepare_out

RATES_DEG_S = [0.1, 1.0, 10.0]  # the paper's three ramp rates (Figs. 2, 3)


H_RANGE = (1.0, 1000.0, "grain diameters", "a layer is at least one grain thick; laboratory chutes hold 10-150 d, "
                                            "the paper's range")
RATE_RANGE = (None, 1000.0, "deg/s", "the paper's 0.1-10 deg/s; a 90 deg tilt in under 0.1 s is an impact, not a "
                                    "ramp")
UT_RANGE = (None, 10.0, "m/s", "the free-fall speed after a 5 m drop; chute surface flows of mm grains are "
                              "below ~1 m/s")
MAX_CELL_SOLVES = 2**24  # sweep: solves x n_cells per command (the default Fig. 3 grid: 90 x 64)
MAX_QS_ROOTS = 10**6  # quasi-static: |h| x |u_t| eq-7 roots (24 characters each in the table)
ROW_BYTES = 1200  # memory of one solve's result: its table row (a dict of 9-14 fields) and columns


def _range_help(r) -> str:
    lo, hi, unit, why = r
    return f"range {'(0' if lo is None else f'[{lo:g}'}, {hi:g}] {unit}: {why}"


def check_h(name, values, unit_name="h"):
    """h/d in :data:`H_RANGE` (a list)."""
    lo, hi, unit, why = H_RANGE
    return check_bounds(name, values, lo, hi, unit, why)


def check_rate(values):
    lo, hi, unit, why = RATE_RANGE
    return check_bounds("rate", values, lo, hi, "deg/s (a magnitude: start ramps up, stop ramps down)", why)


def check_ut(values, name="u_t"):
    lo, hi, unit, why = UT_RANGE
    return check_bounds(name, values, lo, hi, unit, why)


def add_rheology(p) -> None:
    """``--rheology local|nonlocal`` and the NGF flags ``--A --t0 --g-min``
    (:class:`granular_jax.rheology.Nonlocal`; defaults its own, and only with ``--rheology nonlocal``)."""
    r = Nonlocal()
    p.add_argument("--rheology", choices=("local", "nonlocal"), default="local",
                   help="mu(I) (local, the paper's) or nonlocal granular fluidity (Kamrin & Henann)")
    for flag, key, what in (("--A", "A", "NGF nonlocal amplitude"), ("--t0", "t0", "NGF fluidity time scale"),
                            ("--g-min", "g_min", "NGF fluidity floor / seed")):
        lo, hi, unit, why = NONLOCAL_RANGES[key]
        u = f" [{unit}]" if unit else ""
        p.add_argument(flag, type=float, default=None,
                       help=f"{what}{u}, only with --rheology nonlocal (default {getattr(r, key)}; range [0, {hi:g}]"
                            f"{' ' + unit if unit else ''}: {why})")


def nonlocal_rheology(args, rheology: Rheology):
    """The validated :class:`~granular_jax.rheology.Nonlocal` of the flags (with --mu-s/--beta), or
    None for ``--rheology local`` (where --A, --t0 or --g-min given is an error: the local model
    ignores them)."""
    flags = {k: getattr(args, k, None) for k in ("A", "t0", "g_min")}
    if getattr(args, "rheology", "local") != "nonlocal":
        given = [f"--{k.replace('_', '-')}" for k, v in flags.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: only with --rheology nonlocal (the local mu(I) model has no "
                             f"{'such parameter' if len(given) == 1 else 'such parameters'})")
        return None
    r = Nonlocal()
    vals = {k: getattr(r, k) if v is None else v for k, v in flags.items()}
    for k, v in vals.items():
        setattr(args, k, v)
    return Nonlocal(mu_s=rheology.mu_s, beta=rheology.beta, **vals).validate()


def _gib(nbytes: float) -> float:
    return nbytes / 2**30


def register(subparsers) -> None:
    """Add ``sweep``, ``history``, ``quasi-static`` and ``compare`` to the root subparsers."""
    s = subparsers.add_parser("sweep", help="theta_start / theta_stop on a grid (paper Figs. 3, 4)")
    s.add_argument("--protocol", choices=("start", "stop", "both"), default="both")
    s.add_argument("--h", type=numbers("h"), default=parse_numbers("h", "10:150:10"),
                   help=f"h/d (default 10:150:10; {_range_help(H_RANGE)})")
    s.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S),
                   help=f"|theta_dot| [deg/s] (default 0.1,1,10; {_range_help(RATE_RANGE)})")
    s.add_argument("--ut", type=numbers("u_t"), default=None,
                   help=f"start thresholds u_t [m/s], start ramps only (default 0.1; {_range_help(UT_RANGE)})")
    s.add_argument("--u-stop", type=float, default=None,
                   help="stop threshold [m/s], stop ramps only (default 0, arrest; with --rheology nonlocal 7e-4, "
                        "the DEM's: NGF arrest is asymptotic, so it needs u_stop > 0); below the initial flow's "
                        "surface velocity (eq 6 at 24 deg)")
    s.add_argument("--n-cells", type=int, default=64,
                   help=f"grid cells across the layer (default 64; range [4, 4096]); the grid's solves x n_cells "
                        f"is at most 2^24 ({MAX_CELL_SOLVES})")
    s.add_argument("--out", default="results", help="output directory (default results/)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    add_material(s)
    add_rheology(s)
    s.set_defaults(func=cmd_sweep)

    h = subparsers.add_parser("history", help="u_top(theta), u_top(t) and u(z) of start/stop ramps (paper Fig. 2)")
    h.add_argument("--h", type=float, default=110.0, help=f"h/d (default 110; {_range_help(H_RANGE)})")
    h.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S),
                   help=f"|theta_dot| [deg/s] (default 0.1,1,10; {_range_help(RATE_RANGE)})")
    h.add_argument("--profile-deg", type=float, default=20.0, help="angle of the u(z) snapshot [deg]")
    h.add_argument("--out", default="results")
    add_material(h)
    add_rheology(h)
    h.set_defaults(func=cmd_history)

    q = subparsers.add_parser("quasi-static", help="eq 7 starting angles and eq 9 critical thicknesses")
    q.add_argument("--h", type=numbers("h"), default=parse_numbers("h", "10:150:20"),
                   help=f"h/d (default 10:150:20; {_range_help(H_RANGE)}); |h| x |u_t| is at most {MAX_QS_ROOTS}")
    q.add_argument("--ut", type=numbers("u_t"), default=[0.1],
                   help=f"u_t [m/s] (default 0.1; {_range_help(UT_RANGE)}); 'not detected' where u_t is not reached "
                        "below the 80 deg give-up angle")
    q.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S),
                   help=f"|theta_dot| [deg/s] (default 0.1,1,10; {_range_help(RATE_RANGE)})")
    add_material(q)
    add_rheology(q)  # --A only: h_stop does not depend on t0 or g_min
    q.set_defaults(func=cmd_quasi_static)

    c = subparsers.add_parser("compare", help="DEM start/stop angles against the continuum (Fig. 3 with markers)")
    c.add_argument("--dem-angles", required=True, help="angles.csv of DEM runs (granular_jax.tables.ANGLES)")
    c.add_argument("--calibration", help="calibration.json (mu_s, beta[, phi]) to use instead of the flags")
    c.add_argument("--out", default="results")
    c.add_argument("--quiet", action="store_true")
    add_material(c)
    c.set_defaults(func=cmd_compare)


def cmd_sweep(args) -> int:
    rheology, mat = material(args)
    ngf = nonlocal_rheology(args, rheology)
    check_h("h", args.h)
    check_rate(args.rate)
    protocols = ("start", "stop") if args.protocol == "both" else (args.protocol,)
    if "start" not in protocols and args.ut is not None:
        raise ValueError("u_t (--ut): start ramps only; --protocol stop has none (its threshold is --u-stop)")
    if "stop" not in protocols and args.u_stop is not None:
        raise ValueError("u_stop (--u-stop): stop ramps only; --protocol start has none (its thresholds are --ut)")
    if args.ut is None:
        args.ut = [0.1]
    if "start" in protocols:
        check_ut(args.ut)
    if args.u_stop is None:
        args.u_stop = 0.0 if ngf is None else STOP_U_DEM
    check_nonnegative("u_stop", args.u_stop, "m/s")
    if ngf is not None and "stop" in protocols:
        check_positive("u_stop", args.u_stop, "m/s with --rheology nonlocal (NGF arrest is asymptotic)")
    n_cells = check_n_cells(args.n_cells)
    if "stop" in protocols:
        from ..protocol import STOP_THETA0_DEG
        from ..sweep import check_stop_threshold

        check_stop_threshold(args.u_stop, args.h, STOP_THETA0_DEG, rheology.mu_s, rheology.beta, mat)
    nh, nr, nu = len(args.h), len(args.rate), len(args.ut)
    solves = nh * nr * ((nu if "start" in protocols else 0) + (1 if "stop" in protocols else 0))
    terms = " + ".join(t for t, p in ((f"{nu} u_t start", "start"), ("1 stop", "stop")) if p in protocols)
    check_work("sweep", solves * n_cells, MAX_CELL_SOLVES,
               f"{solves:.3g} solves (|h| {nh} x |rate| {nr} x ({terms})) x n_cells {n_cells}: cell-solves",
               memory_bytes=solves * (ROW_BYTES + 8 * n_cells), hint="a smaller grid (--h, --rate, --ut) or "
               "fewer --n-cells, or split it into several commands")
    check_out(args.out)
    enable_x64()
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..continuum.ramps import SolverOptions
    from ..plotting import figure3, figure4
    from ..sweep import sweep, to_table

    t0 = time.perf_counter()
    ds = sweep(args.h, args.rate, args.ut, protocols, mu_s=rheology.mu_s, beta=rheology.beta, u_stop=args.u_stop,
               material=mat, options=SolverOptions(n_cells=n_cells), progress=None if not args.quiet else False,
               nonlocal_rheology=ngf)
    rows = to_table(ds)
    undetected = sum(not r["detected"] for r in rows)
    prepare_out(args.out)
    write_csv(os.path.join(args.out, "sweep.csv"), rows)
    write_netcdf(os.path.join(args.out, "sweep.nc"), ds)
    written = ["sweep.csv", "sweep.nc"]
    if len(ds["u_t_m_s"]) > 1 and "start" in protocols:
        figure4(ds, os.path.join(args.out, "figure4.png"))
        written.append("figure4.png")
    if len(ds["u_t_m_s"]) == 1 or "stop" in protocols:
        figure3(ds, os.path.join(args.out, "figure3.png"))
        written.append("figure3.png")
    print(f"{len(rows)} solves in {time.perf_counter() - t0:.1f} s; wrote {', '.join(written)} to {args.out}")
    if undetected:
        print(f"warning: {undetected} solves never crossed their threshold (empty theta_deg, detected=false)")
    return 0


def cmd_history(args) -> int:
    rheology, mat = material(args)
    rheology = nonlocal_rheology(args, rheology) or rheology
    check_h("h", args.h)
    check_rate(args.rate)
    check_range("profile_deg", args.profile_deg, -15.0, 25.0)
    check_out(args.out)
    enable_x64()
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..continuum.ramps import flow_development, history_tables
    from ..plotting import figure2

    try:
        histories, qs = flow_development(args.h * mat.d, args.rate, rheology, mat, profile_at_deg=args.profile_deg)
    except RuntimeError as e:  # the solver gave up (diffrax's max_steps): name the inputs, one line
        first = (str(e).splitlines() or [""])[0]
        raise ValueError(f"history: the ramps of h = {args.h:g} d at rate {', '.join(f'{r:g}' for r in args.rate)} "
                         f"deg/s did not finish ({first[:160]}); a thinner --h or a faster --rate needs fewer "
                         "steps") from None
    prepare_out(args.out)
    rows, prof = history_tables(histories, mat, args.profile_deg)
    write_csv(os.path.join(args.out, "history.csv"), rows)
    write_csv(os.path.join(args.out, "profiles.csv"), prof)
    figure2(histories, qs, os.path.join(args.out, "figure2.png"), args.profile_deg)
    print(f"wrote history.csv, profiles.csv, figure2.png to {args.out}")
    return 0


def cmd_quasi_static(args) -> int:
    rheology, mat = material(args)
    if args.rheology == "nonlocal":
        given = [f for f, k in (("--t0", "t0"), ("--g-min", "g_min")) if getattr(args, k) is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: quasi-static --rheology nonlocal uses --A only (h_stop, the NGF "
                             "quasi-static stop, does not depend on t0 or g_min)")
    ngf = nonlocal_rheology(args, rheology)
    check_h("h", args.h)
    check_ut(args.ut)
    check_rate(args.rate)
    roots = len(args.h) * len(args.ut)
    check_work("quasi-static", roots, MAX_QS_ROOTS, f"|h| {len(args.h)} x |u_t| {len(args.ut)}: eq-7 roots",
               memory_bytes=roots * 64, hint="a shorter --h or --ut list (the table prints one line per h)")
    enable_x64()
    hs = np.asarray(args.h, dtype=float)
    uts = np.asarray(args.ut, dtype=float)
    rates = np.asarray(args.rate, dtype=float)
    qs = np.rad2deg(np.asarray(theta_start_qs(hs[:, None] * mat.d, uts[None, :], rheology, mat)))
    hc = np.asarray(critical_thickness(np.deg2rad(rates), rheology, mat)) / mat.d
    hcd = np.asarray(critical_thickness_deg_reading(rates, rheology, mat)) / mat.d
    print(f"theta_stop (eq 6, u_t = 0) = arctan(mu_s) = {np.rad2deg(float(theta_stop_qs(rheology))):.3f} deg")
    header = "h/d".rjust(8) + "".join(f"   theta_start(u_t={u:g})".rjust(24) for u in args.ut)
    print(header + "   [deg, eq 7; 'not detected': u_t not reached below 80 deg]")

    def cell(v, width):
        return f"{v:{width}.3f}" if np.isfinite(v) else "not detected".rjust(width)

    for h, row in zip(hs, qs):
        print(f"{h:8g}" + "".join(cell(v, 24) for v in row))
    print("rate [deg/s]   h_c/d (eq 9, theta_dot in rad/s)   h_c/d (theta_dot entered in deg/s, paper Fig. 3)")
    for r, a, b in zip(rates, hc, hcd):
        print(f"{r:12g}   {a:32.1f}   {b:30.1f}")
    if ngf is not None:
        print(f"nonlocal (A = {ngf.A:g}): h_stop(theta) = pi A d / (2 sqrt(tan theta - mu_s)); the angle at which "
              "each h is h_stop (the NGF quasi-static stopping angle) beside arctan(mu_s) and eq 7")
        print("h/d".rjust(8) + "   theta(h = h_stop) [deg]" + "   arctan(mu_s) [deg]" + "   eq 7 (u_t = "
              f"{args.ut[0]:g}) [deg]")
        stop = np.rad2deg(float(theta_stop_qs(rheology)))
        for h, row in zip(hs, qs):
            th = np.rad2deg(np.arctan(ngf.mu_s + (0.5 * np.pi * ngf.A / h) ** 2))
            print(f"{h:8g}   {th:24.3f}   {stop:19.3f}   {cell(row[0], 20)}")
    undetected = int((~np.isfinite(qs)).sum())
    if undetected:
        print(f"warning: {undetected} of {qs.size} eq-7 angles not detected (u_t above u(h) at the 80 deg give-up "
              "angle)")
    return 0


def cmd_compare(args) -> int:
    rheology, mat = material(args)
    if args.calibration:
        cal = tables.read_calibration(args.calibration)
        try:  # the documented ranges (params.RANGES), naming the file
            rheology = Rheology(mu_s=float(cal["mu_s"]), beta=float(cal["beta"])).validate()
            if cal.get("phi") is not None:
                mat = Material(rho=mat.rho, d=mat.d, phi=float(cal["phi"]), g=mat.g).validate()
        except ValueError as e:
            raise ValueError(f"{args.calibration}: {e}") from None
    tables.read_angles(args.dem_angles)  # validate before any work or output
    check_out(args.out)
    enable_x64()
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..compare import compare
    from ..plotting import figure3

    groups, ds = compare(args.dem_angles, rheology, mat, progress=None if not args.quiet else False)
    prepare_out(args.out)
    write_csv(os.path.join(args.out, "compare.csv"), groups)
    figure3(ds, os.path.join(args.out, "compare.png"), dem=groups)
    print(f"mu_s = {rheology.mu_s:g}, beta = {rheology.beta:g}, phi = {mat.phi:g}; "
          f"{len(groups)} DEM groups; wrote compare.csv, compare.png to {args.out}")
    return 0
