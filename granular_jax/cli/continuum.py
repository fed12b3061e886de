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
from .._checks import check_nonnegative, check_positive, check_range, parse_numbers
from ..io import write_csv, write_netcdf
from ..params import Material, Rheology
from ..protocol import STOP_U_DEM
from ..rheology import (
    Nonlocal,
    critical_thickness,
    critical_thickness_deg_reading,
    theta_start_qs,
    theta_stop_qs,
)
from .common import add_material, check_n_cells, check_out, enable_x64, material, numbers, prepare_out

RATES_DEG_S = [0.1, 1.0, 10.0]  # the paper's three ramp rates (Figs. 2, 3)


def add_rheology(p) -> None:
    """``--rheology local|nonlocal`` and the NGF flags ``--A --t0 --g-min``
    (:class:`granular_jax.rheology.Nonlocal`; defaults its own)."""
    r = Nonlocal()
    p.add_argument("--rheology", choices=("local", "nonlocal"), default="local",
                   help="mu(I) (local, the paper's) or nonlocal granular fluidity (Kamrin & Henann)")
    p.add_argument("--A", type=float, default=r.A, help=f"NGF nonlocal amplitude (default {r.A})")
    p.add_argument("--t0", type=float, default=r.t0, help=f"NGF fluidity time scale [s] (default {r.t0})")
    p.add_argument("--g-min", type=float, default=r.g_min, help=f"NGF fluidity floor / seed [1/s] (default {r.g_min})")


def nonlocal_rheology(args, rheology: Rheology):
    """The validated :class:`~granular_jax.rheology.Nonlocal` of the flags (with --mu-s/--beta), or
    None for ``--rheology local``."""
    if getattr(args, "rheology", "local") != "nonlocal":
        return None
    return Nonlocal(mu_s=rheology.mu_s, beta=rheology.beta, A=args.A, t0=args.t0, g_min=args.g_min).validate()


def register(subparsers) -> None:
    """Add ``sweep``, ``history``, ``quasi-static`` and ``compare`` to the root subparsers."""
    s = subparsers.add_parser("sweep", help="theta_start / theta_stop on a grid (paper Figs. 3, 4)")
    s.add_argument("--protocol", choices=("start", "stop", "both"), default="both")
    s.add_argument("--h", type=numbers("h"), default=parse_numbers("h", "10:150:10"), help="h/d (default 10:150:10)")
    s.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S), help="|theta_dot| [deg/s]")
    s.add_argument("--ut", type=numbers("u_t"), default=[0.1], help="start thresholds u_t [m/s]")
    s.add_argument("--u-stop", type=float, default=None,
                   help="stop threshold [m/s] (default 0, arrest; with --rheology nonlocal 7e-4, the DEM's: "
                        "NGF arrest is asymptotic, so it needs u_stop > 0)")
    s.add_argument("--n-cells", type=int, default=64, help="grid cells across the layer")
    s.add_argument("--out", default="results", help="output directory (default results/)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    add_material(s)
    add_rheology(s)
    s.set_defaults(func=cmd_sweep)

    h = subparsers.add_parser("history", help="u_top(theta), u_top(t) and u(z) of start/stop ramps (paper Fig. 2)")
    h.add_argument("--h", type=float, default=110.0, help="h/d (default 110)")
    h.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S), help="|theta_dot| [deg/s]")
    h.add_argument("--profile-deg", type=float, default=20.0, help="angle of the u(z) snapshot [deg]")
    h.add_argument("--out", default="results")
    add_material(h)
    add_rheology(h)
    h.set_defaults(func=cmd_history)

    q = subparsers.add_parser("quasi-static", help="eq 7 starting angles and eq 9 critical thicknesses")
    q.add_argument("--h", type=numbers("h"), default=parse_numbers("h", "10:150:20"), help="h/d")
    q.add_argument("--ut", type=numbers("u_t"), default=[0.1], help="u_t [m/s]")
    q.add_argument("--rate", type=numbers("rate"), default=list(RATES_DEG_S), help="|theta_dot| [deg/s]")
    add_material(q)
    add_rheology(q)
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
    check_positive("h", args.h, "grain diameters")
    check_positive("rate", args.rate, "deg/s (a magnitude: start ramps up, stop ramps down)")
    protocols = ("start", "stop") if args.protocol == "both" else (args.protocol,)
    if "start" in protocols:
        check_positive("u_t", args.ut, "m/s")
    if args.u_stop is None:
        args.u_stop = 0.0 if ngf is None else STOP_U_DEM
    check_nonnegative("u_stop", args.u_stop, "m/s")
    if ngf is not None and "stop" in protocols:
        check_positive("u_stop", args.u_stop, "m/s with --rheology nonlocal (NGF arrest is asymptotic)")
    n_cells = check_n_cells(args.n_cells)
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
    check_positive("h", args.h, "grain diameters")
    check_positive("rate", args.rate, "deg/s")
    check_range("profile_deg", args.profile_deg, -15.0, 25.0)
    check_out(args.out)
    enable_x64()
    # the solver stack (diffrax, optax, matplotlib) loads only for the command that runs: --help stays fast
    from ..continuum.ramps import flow_development, history_tables
    from ..plotting import figure2

    histories, qs = flow_development(args.h * mat.d, args.rate, rheology, mat, profile_at_deg=args.profile_deg)
    prepare_out(args.out)
    rows, prof = history_tables(histories, mat, args.profile_deg)
    write_csv(os.path.join(args.out, "history.csv"), rows)
    write_csv(os.path.join(args.out, "profiles.csv"), prof)
    figure2(histories, qs, os.path.join(args.out, "figure2.png"), args.profile_deg)
    print(f"wrote history.csv, profiles.csv, figure2.png to {args.out}")
    return 0


def cmd_quasi_static(args) -> int:
    rheology, mat = material(args)
    ngf = nonlocal_rheology(args, rheology)
    check_positive("h", args.h, "grain diameters")
    check_positive("u_t", args.ut, "m/s")
    check_positive("rate", args.rate, "deg/s")
    enable_x64()
    hs = np.asarray(args.h, dtype=float)
    print(f"theta_stop (eq 6, u_t = 0) = arctan(mu_s) = {np.rad2deg(float(theta_stop_qs(rheology))):.3f} deg")
    header = "h/d".rjust(8) + "".join(f"   theta_start(u_t={u:g})".rjust(24) for u in args.ut)
    print(header + "   [deg, eq 7]")
    for h in hs:
        vals = [np.rad2deg(float(theta_start_qs(h * mat.d, u, rheology, mat))) for u in args.ut]
        print(f"{h:8g}" + "".join(f"{v:24.3f}" for v in vals))
    print("rate [deg/s]   h_c/d (eq 9, theta_dot in rad/s)   h_c/d (theta_dot entered in deg/s, paper Fig. 3)")
    for r in args.rate:
        hc = float(critical_thickness(np.deg2rad(r), rheology, mat)) / mat.d
        hcd = float(critical_thickness_deg_reading(r, rheology, mat)) / mat.d
        print(f"{r:12g}   {hc:32.1f}   {hcd:30.1f}")
    if ngf is not None:
        print(f"nonlocal (A = {ngf.A:g}): h_stop(theta) = pi A d / (2 sqrt(tan theta - mu_s)); the angle at which "
              "each h is h_stop (the NGF quasi-static stopping angle) beside arctan(mu_s) and eq 7")
        print("h/d".rjust(8) + "   theta(h = h_stop) [deg]" + "   arctan(mu_s) [deg]" + "   eq 7 (u_t = "
              f"{args.ut[0]:g}) [deg]")
        for h in hs:
            th = np.rad2deg(np.arctan(ngf.mu_s + (0.5 * np.pi * ngf.A / h) ** 2))
            eq7 = np.rad2deg(float(theta_start_qs(h * mat.d, args.ut[0], rheology, mat)))
            print(f"{h:8g}   {th:24.3f}   {np.rad2deg(float(theta_stop_qs(rheology))):19.3f}   {eq7:20.3f}")
    return 0


def cmd_compare(args) -> int:
    rheology, mat = material(args)
    if args.calibration:
        cal = tables.read_calibration(args.calibration)
        rheology = Rheology(mu_s=float(cal["mu_s"]), beta=float(cal["beta"])).validate()
        if cal.get("phi") is not None:
            mat = Material(rho=mat.rho, d=mat.d, phi=float(cal["phi"]), g=mat.g).validate()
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
