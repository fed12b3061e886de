"""``granular-jax``: the command line.

Subcommands: ``sweep`` (paper Figs. 3 and 4), ``history`` (Fig. 2), ``quasi-static``
(eqs 7 and 9 as a table) and ``dem ...`` (the particle model). Lists are ``10,20,30``,
ranges ``10:150:10`` (inclusive); material flags are SI. Bad input prints one line naming
the parameter and exits with status 2, before anything is written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from ._checks import check_positive, check_range, parse_numbers
from .params import Material, Rheology


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (no usage dump) and exit 2."""

    def error(self, message):
        raise ValueError(f"{self.prog}: {message}")


def _numbers(name):
    def parse(text):
        try:
            return parse_numbers(name, text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    parse.__name__ = name
    return parse


def _add_material(p):
    m, r = Material(), Rheology()
    p.add_argument("--mu-s", type=float, default=r.mu_s, help=f"static friction coefficient (default {r.mu_s})")
    p.add_argument("--beta", type=float, default=r.beta, help=f"mu(I) slope beta (default {r.beta})")
    p.add_argument("--phi", type=float, default=m.phi, help=f"solid fraction (default {m.phi})")
    p.add_argument("--d", type=float, default=m.d, help=f"grain diameter [m] (default {m.d})")
    p.add_argument("--rho", type=float, default=m.rho, help=f"grain density [kg/m^3] (default {m.rho})")


def _material(args):
    return (Rheology(mu_s=args.mu_s, beta=args.beta).validate(),
            Material(rho=args.rho, d=args.d, phi=args.phi).validate())


def _x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _prepare_out(path):
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"out: {path!r} exists and is not a directory")
    if not os.path.isdir(parent):
        raise ValueError(f"out: parent directory {parent!r} does not exist")
    os.makedirs(path, exist_ok=True)


def cmd_sweep(args) -> int:
    rheology, material = _material(args)
    check_positive("h", args.h, "grain diameters")
    check_positive("rate", args.rate, "deg/s (a magnitude: start ramps up, stop ramps down)")
    protocols = ("start", "stop") if args.protocol == "both" else (args.protocol,)
    if "start" in protocols:
        check_positive("u_t", args.ut, "m/s")
    if args.u_stop < 0:
        raise ValueError(f"u_stop must be >= 0 m/s, got {args.u_stop:g}")
    check_range("n_cells", args.n_cells, 3, 4097)
    _x64()
    from .continuum.ramps import SolverOptions
    from .io import write_csv, write_netcdf
    from .plotting import figure3, figure4
    from .sweep import sweep, to_table

    t0 = time.perf_counter()
    ds = sweep(args.h, args.rate, args.ut, protocols, mu_s=rheology.mu_s, beta=rheology.beta, u_stop=args.u_stop,
               material=material, options=SolverOptions(n_cells=int(args.n_cells)),
               progress=None if not args.quiet else False)
    rows = to_table(ds)
    undetected = sum(not r["detected"] for r in rows)
    _prepare_out(args.out)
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
    rheology, material = _material(args)
    check_positive("h", args.h, "grain diameters")
    check_positive("rate", args.rate, "deg/s")
    check_range("profile_deg", args.profile_deg, -15.0, 25.0)
    _x64()
    from .continuum.ramps import flow_development
    from .io import write_csv
    from .plotting import figure2

    histories, qs = flow_development(args.h * material.d, args.rate, rheology, material,
                                     profile_at_deg=args.profile_deg)
    _prepare_out(args.out)
    rows, prof = [], []
    for (prot, rate), hist in histories.items():
        for t, th, u in zip(hist["t_s"], hist["theta_deg"], hist["u_top_m_s"]):
            rows.append(dict(protocol=prot, rate_deg_s=rate, t_s=t, theta_deg=th, u_top_m_s=u))
        for z, u in zip(hist.get("z_m", []), hist.get("u_profile_m_s", [])):
            prof.append(dict(protocol=prot, rate_deg_s=rate, theta_deg=args.profile_deg, z_over_d=z / material.d,
                             u_m_s=u))
    write_csv(os.path.join(args.out, "history.csv"), rows)
    write_csv(os.path.join(args.out, "profiles.csv"), prof)
    figure2(histories, qs, os.path.join(args.out, "figure2.png"), args.profile_deg)
    print(f"wrote history.csv, profiles.csv, figure2.png to {args.out}")
    return 0


def cmd_quasi_static(args) -> int:
    rheology, material = _material(args)
    check_positive("h", args.h, "grain diameters")
    check_positive("u_t", args.ut, "m/s")
    check_positive("rate", args.rate, "deg/s")
    _x64()
    from .rheology import critical_thickness, critical_thickness_deg_reading, theta_start_qs, theta_stop_qs

    hs = np.asarray(args.h, dtype=float)
    print(f"theta_stop (eq 6, u_t = 0) = arctan(mu_s) = {np.rad2deg(float(theta_stop_qs(rheology))):.3f} deg")
    header = "h/d".rjust(8) + "".join(f"   theta_start(u_t={u:g})".rjust(24) for u in args.ut)
    print(header + "   [deg, eq 7]")
    for h in hs:
        vals = [np.rad2deg(float(theta_start_qs(h * material.d, u, rheology, material))) for u in args.ut]
        print(f"{h:8g}" + "".join(f"{v:24.3f}" for v in vals))
    print("rate [deg/s]   h_c/d (eq 9, theta_dot in rad/s)   h_c/d (theta_dot entered in deg/s, paper Fig. 3)")
    for r in args.rate:
        hc = float(critical_thickness(np.deg2rad(r), rheology, material)) / material.d
        hcd = float(critical_thickness_deg_reading(r, rheology, material)) / material.d
        print(f"{r:12g}   {hc:32.1f}   {hcd:30.1f}")
    return 0


def cmd_compare(args) -> int:
    import json

    rheology, material = _material(args)
    if args.calibration:
        if not os.path.isfile(args.calibration):
            raise ValueError(f"calibration: no such file {args.calibration!r}")
        with open(args.calibration) as f:
            cal = json.load(f)
        for k in ("mu_s", "beta"):
            if not isinstance(cal.get(k), (int, float)):
                raise ValueError(f"calibration: {args.calibration} has no number {k!r}")
        rheology = Rheology(mu_s=float(cal["mu_s"]), beta=float(cal["beta"])).validate()
        if isinstance(cal.get("phi"), (int, float)):
            material = Material(rho=material.rho, d=material.d, phi=float(cal["phi"])).validate()
    _x64()
    from .compare import compare
    from .debias import read_angles
    from .io import write_csv
    from .plotting import figure3

    read_angles(args.dem_angles)  # validate before any work or output
    groups, ds = compare(args.dem_angles, rheology, material, progress=None if not args.quiet else False)
    _prepare_out(args.out)
    write_csv(os.path.join(args.out, "compare.csv"), groups)
    figure3(ds, os.path.join(args.out, "compare.png"), dem=groups)
    print(f"mu_s = {rheology.mu_s:g}, beta = {rheology.beta:g}, phi = {material.phi:g}; "
          f"{len(groups)} DEM groups; wrote compare.csv, compare.png to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="granular-jax", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"granular-jax {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("sweep", help="theta_start / theta_stop on a grid (paper Figs. 3, 4)")
    s.add_argument("--protocol", choices=("start", "stop", "both"), default="both")
    s.add_argument("--h", type=_numbers("h"), default=parse_numbers("h", "10:150:10"), help="h/d (default 10:150:10)")
    s.add_argument("--rate", type=_numbers("rate"), default=[0.1, 1.0, 10.0], help="|theta_dot| [deg/s]")
    s.add_argument("--ut", type=_numbers("u_t"), default=[0.1], help="start thresholds u_t [m/s]")
    s.add_argument("--u-stop", type=float, default=0.0, help="stop threshold [m/s] (0: arrest)")
    s.add_argument("--n-cells", type=int, default=64, help="grid cells across the layer")
    s.add_argument("--out", default="results", help="output directory (default results/)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_material(s)
    s.set_defaults(func=cmd_sweep)

    h = sub.add_parser("history", help="u_top(theta), u_top(t) and u(z) of start/stop ramps (paper Fig. 2)")
    h.add_argument("--h", type=float, default=110.0, help="h/d (default 110)")
    h.add_argument("--rate", type=_numbers("rate"), default=[0.1, 1.0, 10.0], help="|theta_dot| [deg/s]")
    h.add_argument("--profile-deg", type=float, default=20.0, help="angle of the u(z) snapshot [deg]")
    h.add_argument("--out", default="results")
    _add_material(h)
    h.set_defaults(func=cmd_history)

    q = sub.add_parser("quasi-static", help="eq 7 starting angles and eq 9 critical thicknesses")
    q.add_argument("--h", type=_numbers("h"), default=parse_numbers("h", "10:150:20"), help="h/d")
    q.add_argument("--ut", type=_numbers("u_t"), default=[0.1], help="u_t [m/s]")
    q.add_argument("--rate", type=_numbers("rate"), default=[0.1, 1.0, 10.0], help="|theta_dot| [deg/s]")
    _add_material(q)
    q.set_defaults(func=cmd_quasi_static)

    c = sub.add_parser("compare", help="DEM start/stop angles against the continuum (Fig. 3 with markers)")
    c.add_argument("--dem-angles", required=True, help="angles.csv of DEM runs (the debias table format)")
    c.add_argument("--calibration", help="calibration.json (mu_s, beta[, phi]) to use instead of the flags")
    c.add_argument("--out", default="results")
    c.add_argument("--quiet", action="store_true")
    _add_material(c)
    c.set_defaults(func=cmd_compare)

    from .dem.cli import register as register_dem

    register_dem(sub)
    for extra in ("calibrate", "debias"):
        try:
            mod = __import__(f"granular_jax.{extra}_cli", fromlist=["register"])
        except ModuleNotFoundError:
            continue
        mod.register(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args))
    except ValueError as e:
        print(f"granular-jax: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("granular-jax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
