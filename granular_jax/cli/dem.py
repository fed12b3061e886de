"""``granular-jax dem prepare|run|plot|flow-curve|angles``: the particle model's commands.

Every flag's default is a field of :class:`granular_jax.dem.settings.Settings` (or a grid
default beside it); the work is done by :mod:`granular_jax.dem` (``prepare``,
``protocol_run.run_protocol``, ``flowcurve``, the run's files by ``run_files.RunFiles``):
this module only parses, validates and reports. Bad input is one line and exit status 2, before
anything is written. A run that blows up (NaN/inf, grains leaving the box) keeps its last
good state as ``checkpoint.npz``, names it in one line and exits with status 3
(:data:`granular_jax.cli.common.EXIT_BLOWUP`); nothing else is written.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np

from .._checks import check_choice, check_nonnegative, check_positive, check_range
from ..dem.errors import BlowUpError, NotSteadyError
from ..dem.files import packing_meta, read_npz, save_state, write_profiles
from ..dem.flowcurve import OurEngine, check_grid, flow_curve, packings_for_angles, start_stop_angles
from ..dem.lammps import LammpsEngine, executable
from ..dem.plot import plot_run
from ..dem.prepare import check_geometry, prepare
from ..dem.protocol_run import run_protocol
from ..dem.run_files import RunFiles, check_ensemble, check_resume
from ..dem.series import series_si
from ..dem.settings import CAMPAIGN_ANGLES, CAMPAIGN_H, CAMPAIGN_RATES, H_OVER_D, Settings
from ..dem.system import FLOAT32_MIN_STIFFNESS, Units, check_dt_ratio
from ..params import Contact, Material
from ..protocol import LAB_THETA0_DEG, START_THETA0_DEG, START_U_T, STOP_THETA0_DEG, STOP_U_DEM, Protocol
from ..tables import write_timeseries
from . import dem_open, lammps
from .common import check_out, enable_x64, numbers
from .dem_flags import (DEFAULTS, check_float32, check_kind, check_snapshot_every, flag, law_flags, reporting_blowups,
                        resumed_law, run_kind, window_of)

# ---------------------------------------------------------------------------------- flags


def _packing_flags(p) -> None:
    """The flags of a packing: period, seed, contact law, stages, precision."""
    flag(p, "--lx", "lx", "period in x [d]")
    flag(p, "--seed", "seed", "random seed", type=int)
    law_flags(p)
    flag(p, "--pour-s", "pour_s", "pour for at most this [s]")
    flag(p, "--flow-s", "flow_s", "then flow at 24 deg until steady (see --steady-window), at most this [s]")
    flag(p, "--steady-window", "steady_window_s", "steadiness test before a ramp: drift of u_top between the "
          "halves of this trailing window < --steady-tol [s]; 0: no test, flow for exactly --flow-s / --preflow")
    flag(p, "--settle-s", "settle_s", "then settle at 8 deg for at most this [s]")
    p.add_argument("--float32", action="store_true",
                   help=f"single precision (needs --stiffness-scale >= {FLOAT32_MIN_STIFFNESS:g})")


def _campaign_flags(p) -> None:
    """The flags of dem flow-curve and dem angles (besides their grids)."""
    flag(p, "--h", None, "thicknesses [d]", type=numbers("h"), default=CAMPAIGN_H)
    _packing_flags(p)
    flag(p, "--packings", "packings", "packings per thickness", type=int)
    flag(p, "--duration", "duration_s", "simulated seconds per angle of the ladder (dem angles: of the steady "
          "flow at --theta-top)")
    flag(p, "--first-factor", "first_factor", "the top angle runs this x duration")
    flag(p, "--steady-tol", "steady_tol", "max relative drift of u_top")
    flag(p, "--preflow", "preflow_s", "stop ramps flow at --theta-top / the top angle until steady, at most this [s]")
    flag(p, "--u-flow", "u_flow", "flowing if the late u_top exceeds this [m/s]")
    p.add_argument("--engine", default="ours", help="ours (this package's DEM) or lammps: the same packings "
                   "(prepared by ours), angles, durations, steadiness test and tables, the flows run on LAMMPS "
                   "(extra [lammps]; its run directories under OUT/lammps) (default ours)")
    p.add_argument("--np", type=int, default=1, help="--engine lammps: MPI ranks per LAMMPS run (default 1)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True, help="output directory")


def _settings(args, **more) -> Settings:
    """The Settings of a command's flags (those it has), validated."""
    names = dict(lx="lx", seed="seed", stiffness_scale="stiffness_scale", dt="dt_over_tcol", pour_s="pour_s",
                 flow_s="flow_s", settle_s="settle_s", float32="float32", packings="packings",
                 duration="duration_s", first_factor="first_factor", steady_tol="steady_tol", u_flow="u_flow",
                 steady_window="steady_window_s", preflow="preflow_s", until_steady="until_steady_s")
    kw = {field: getattr(args, flag) for flag, field in names.items() if getattr(args, flag, None) is not None}
    return dataclasses.replace(DEFAULTS, **kw, **more).validate()


# ---------------------------------------------------------------------------------- dem prepare


def cmd_prepare(args) -> int:
    st = _settings(args)
    if args.fill_angle is not None and not args.open:
        raise ValueError("fill-angle: only with --open (a periodic packing settles at 8 deg)")
    check_geometry(args.h, st.lx)
    out = args.out if args.out.endswith(".npz") else args.out + ".npz"
    parent = os.path.dirname(os.path.abspath(out))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise ValueError(f"out: {parent!r} is a file, not a directory")
    if not os.path.isdir(parent):
        raise ValueError(f"out: directory {parent!r} does not exist")
    if os.path.isdir(out):
        raise ValueError(f"out: {out!r} is a directory")
    check_out(parent)  # the directory the packing is written into can be written (tried, not assumed)
    if args.open:
        return dem_open.cmd_prepare_open(args, st, out)
    enable_x64(not st.float32)

    mat, con = Material(), Contact()
    sim, info = prepare(args.h, st.lx, st.seed, st.law(mat, con), Units.of(mat), pour_s=st.pour_s, flow_s=st.flow_s,
                        settle_s=st.settle_s, dtype=st.dtype, steady_window_s=st.steady_window_s,
                        steady_tol=st.steady_tol, u_flow=st.u_flow, log=lambda m: print(m, file=sys.stderr))
    save_state(out, sim, packing_meta(info, mat, con, st.stiffness_scale, st.dt_over_tcol), kind="packing")
    print(f"wrote {out}: {info['n_mobile']} grains, h = {args.h:g} d, lx = {st.lx:g} d")
    return 0


# ---------------------------------------------------------------------------------- dem run












def run_params(args, kind: str, angle: float, thr: float) -> dict:
    """The parameters of a periodic ``dem run`` (result.json's, a checkpoint's ``meta["run"]``)
    besides the law's and the packing's identity (added by RunFiles)."""
    return dict(protocol=args.protocol, rate_deg_s=args.rate, window_s=args.window, duration_s=args.duration,
                packing=args.packing, threshold_m_s=thr, angle_deg=angle, preflow_s=args.preflow,
                steady_window_s=args.steady_window, preflow_min_s=args.preflow_min, steady_tol=args.steady_tol)




def _validate_run(args) -> tuple[str, float, float]:
    for name, value in (("u-stop", args.u_stop), ("camera", args.camera), ("camera-width", args.camera_width)):
        if value is not None:
            raise ValueError(f"{name}: only with --protocol erosion, not {args.protocol}")
    run = run_kind(args)
    check_positive("duration", args.duration, "s")
    if args.stiffness_scale is not None:
        check_positive("stiffness-scale", args.stiffness_scale)
    if args.dt is not None:
        check_dt_ratio(args.dt)
    check_positive("checkpoint-every", args.checkpoint_every, "s")
    window_of(args)
    check_nonnegative("preflow", args.preflow, "s")
    check_nonnegative("steady-window", args.steady_window, "s")
    check_nonnegative("preflow-min", args.preflow_min, "s")
    check_positive("steady-tol", args.steady_tol)
    if args.preflow_min > args.preflow:
        raise ValueError(f"preflow-min: {args.preflow_min:g} s is longer than the limit --preflow "
                         f"{args.preflow:g} s")
    if args.protocol == "stop" and args.steady_window > 0 and args.preflow < max(2 * args.steady_window,
                                                                                 args.preflow_min):
        raise ValueError(f"preflow: the limit {args.preflow:g} s is shorter than 2 x --steady-window "
                         f"({args.steady_window:g} s, the test needs two windows) / --preflow-min "
                         f"({args.preflow_min:g} s)")
    if args.snapshot_every is not None:
        check_positive("snapshot-every", args.snapshot_every, "s")
    if args.float32 and args.stiffness_scale is not None:
        check_float32(True, args.stiffness_scale)
    check_out(args.out)
    for path in _packings(args):
        _, meta = read_npz(path)  # a one-line ValueError unless a packing whose state can run
        check_kind(path, meta, args.protocol)
        if args.float32 and args.stiffness_scale is None:
            check_float32(True, meta["stiffness_scale"], " (the packing's; give --stiffness-scale)")
        if args.snapshot_every is not None:
            check_snapshot_every(args, meta)
    if len(_packings(args)) > 1:
        check_ensemble(_packings(args))
    if args.resume:
        ck = os.path.join(args.out, "checkpoint.npz")
        if not os.path.isfile(ck):
            raise ValueError(f"resume: no checkpoint.npz in {args.out!r}")
        check_resume(ck, args.packing, dict(run_params(args, *run), **resumed_law(args)))
    return run


def _packings(args) -> list[str]:
    return [args.packing] if isinstance(args.packing, str) else list(args.packing)


def ensemble_summary(result: dict, keys=("theta_start_deg", "theta_stop_deg", "u_top_m_s")) -> dict:
    """Mean, sample standard deviation and count over an ensemble's members of each per-member
    value of ``keys`` in ``result`` (None and NaN left out): {key: dict(mean, std, n)}."""
    out = {}
    for k in keys:
        if isinstance(result.get(k), list):
            x = np.array([np.nan if v is None else v for v in result[k]], float)
            x = x[np.isfinite(x)]
            out[k] = dict(mean=float(x.mean()) if x.size else None,
                          std=float(x.std(ddof=1)) if x.size > 1 else None, n=int(x.size))
    return out


def run_files(args, params: dict) -> RunFiles:
    """The :class:`~granular_jax.dem.run_files.RunFiles` of ``dem run``'s flags."""
    return RunFiles(args.out, args.packing, dict(protocol=args.protocol, rate_deg_s=args.rate, window_s=args.window,
                                                 duration_s=args.duration, packing=args.packing, **params),
                    resume=args.resume, float32=args.float32, stiffness_scale=args.stiffness_scale,
                    dt_over_tcol=args.dt, checkpoint_every_s=args.checkpoint_every,
                    snapshot_every_s=args.snapshot_every, progress=not args.quiet)


def cmd_run(args) -> int:
    args.packing = args.packing[0] if len(args.packing) == 1 else list(args.packing)
    if args.protocol == "erosion":
        if not isinstance(args.packing, str):
            raise ValueError(f"packing: --protocol erosion runs one open-chute packing, got {len(args.packing)}")
        return dem_open.cmd_run_erosion(args)
    kind, angle, thr = _validate_run(args)
    enable_x64(not args.float32)
    protocol = Protocol.make(kind, args.rate, thr, angle, dem=True)
    run = run_files(args, {})
    params = run_params(args, kind, angle, thr)
    run.params.update({k: params[k] for k in ("threshold_m_s", "angle_deg", "preflow_s", "steady_window_s",
                                              "preflow_min_s", "steady_tol")})
    run.start(args.duration + (args.preflow if kind == "stop" and args.preflow > 0 else 0.0),  # at most
              f"dem run {args.protocol}")
    sim = run.sim
    try:
        sim, res = run_protocol(sim, protocol, args.duration, preflow_s=args.preflow,
                                steady_window_s=args.steady_window, preflow_min_s=args.preflow_min,
                                steady_tol=args.steady_tol, window_s=args.window, resume=run.resume,
                                on_chunk=run.on_chunk)
    except BlowUpError as e:
        raise run.blew_up(e) from None
    except NotSteadyError as e:  # the pre-flow hit --preflow: a user limit, exit 2 (resumable with a larger one)
        run.checkpoint(e.sim if e.sim is not None else run.sim)
        raise ValueError(f"{str(e).splitlines()[0]} (checkpoint: {run.ck}; --resume with a larger --preflow "
                         "continues it)") from None
    finally:
        run.pbar.close()
    profiles, members = res.pop("profiles", None), res.pop("member_profiles", None)
    if profiles is not None:  # an ensemble's: the average over its members
        write_profiles(os.path.join(args.out, "profiles.csv"), profiles, sim.units)
    ser = series_si(sim)
    if sim.batched:
        for k, d in enumerate(run.member_dirs()):
            write_timeseries(os.path.join(d, "timeseries.csv"), {key: v[:, k] for key, v in ser.items()})
            if members is not None:
                write_profiles(os.path.join(d, "profiles.csv"), members[k], sim.units)
        res["ensemble"] = ensemble_summary(res)
    else:
        write_timeseries(os.path.join(args.out, "timeseries.csv"), ser)
    result = run.finish(sim, res)
    shown = ("theta_start_deg", "theta_stop_deg", "u_top_m_s")
    if sim.batched:
        print(f"wrote {args.out} ({len(run.member_dirs())} packings, per packing in {args.out}/p<k>/): " + ", ".join(
            f"{k} = {v['mean']:.6g} +- {v['std'] or 0:.3g} (n = {v['n']})" for k, v in result["ensemble"].items()
            if v["mean"] is not None))
    else:
        print(f"wrote {args.out}: " + ", ".join(f"{k} = {result[k]}" for k in shown if k in result))
    return 0


# ---------------------------------------------------------------------------------- dem plot


def cmd_plot(args) -> int:
    if not os.path.isdir(args.run) or not os.path.isfile(os.path.join(args.run, "timeseries.csv")):
        raise ValueError(f"run: {args.run!r} is not a DEM run directory (no timeseries.csv)")
    paths = plot_run(args.run)
    print("wrote " + ", ".join(paths))
    return 0


# ---------------------------------------------------------------------------------- campaigns


def _campaign(args, rates=(), **more):
    """(settings, thicknesses) of dem flow-curve / dem angles, validated; nothing written.
    The memory of the largest batch (packings x ``rates`` of one thickness) is estimated."""
    st = _settings(args, **more)
    h_list, _ = check_grid(args.h, getattr(args, "angle", None) or [st.theta_top_deg])
    members = int(st.packings) * max(1, len(rates or ()))
    for h in h_list:
        check_geometry(h, st.lx, members, "packings" if not rates else "packings x rates")
    check_out(args.out)
    enable_x64(not st.float32)
    return st, h_list


def _log(args):
    return (lambda m: print(m, file=sys.stderr)) if not args.quiet else None


def _engine(args):
    """The campaign engine of --engine: ours (:class:`granular_jax.dem.flowcurve.OurEngine`)
    or lammps (:class:`granular_jax.dem.lammps.LammpsEngine`, the same campaign run through
    LAMMPS, ``--np`` MPI ranks; exit 2 naming the extra if LAMMPS is missing)."""
    check_choice("engine", args.engine, ("ours", "lammps"))
    if args.engine == "ours":
        if args.np != 1:
            raise ValueError(f"np: only with --engine lammps (MPI ranks of LAMMPS), got --np {args.np}")
        return OurEngine()
    if args.np < 1:
        raise ValueError(f"np must be >= 1, got {args.np}")
    executable("lmp", "lammps")
    if args.np > 1:
        executable("mpiexec", "mpich")
    return LammpsEngine(np_=args.np)


def cmd_flow_curve(args) -> int:
    if (args.until_steady or 0) > 0 and args.engine != "ours":
        raise ValueError("until-steady: only with --engine ours (the LAMMPS ladder runs --duration per angle)")
    rates = args.rates or []
    if rates:
        check_positive("rates", rates, "deg/s")
    engine = _engine(args)
    st, h_list = _campaign(args, rates)
    _, angles = check_grid(h_list, args.angle)
    t0 = time.perf_counter()
    runs, local, kept = flow_curve(h_list, angles, st, out=args.out, progress=not args.quiet, log=_log(args),
                                   keep=True, engine=engine)
    n_st = sum(r["steady"] for r in runs)
    n_fl = sum(r["flowing"] for r in runs)
    print(f"wrote {args.out}/runs.csv, local.csv, flowcurve.nc: {len(runs)} runs, {n_fl} flowing, {n_st} steady, "
          f"{len(local)} bulk bins ({time.perf_counter() - t0:.0f} s)")
    if rates:
        rows = start_stop_angles(kept, rates, st, out=args.out, progress=not args.quiet, engine=engine)
        print(f"wrote {args.out}/angles.csv: {sum(r['detected'] for r in rows)} of {len(rows)} ramps detected")
    return 0


def cmd_angles(args) -> int:
    engine = _engine(args)
    check_positive("rates", args.rates, "deg/s")
    check_range("theta-top", args.theta_top, 0.0, 90.0, "deg")
    check_range("theta0", args.theta0, 0.0, 90.0, "deg")
    if args.theta0 >= args.theta_top:
        raise ValueError(f"theta0: start ramps begin at rest at {args.theta0:g} deg, which must be below "
                         f"--theta-top {args.theta_top:g} deg (where stop ramps flow)")
    st, h_list = _campaign(args, args.rates, theta_top_deg=args.theta_top, start_theta0_deg=args.theta0)
    kept = packings_for_angles(h_list, st, log=_log(args), engine=engine)
    rows = start_stop_angles(kept, args.rates, st, out=args.out, progress=not args.quiet, engine=engine)
    print(f"wrote {args.out}/angles.csv: {sum(r['detected'] for r in rows)} of {len(rows)} ramps detected")
    return 0


# ---------------------------------------------------------------------------------- register


def register(subparsers) -> None:
    """Add ``dem`` with prepare, run, plot, flow-curve and angles to the root subparsers."""
    dem = subparsers.add_parser("dem", help="2D frictional DEM of the periodic chute")
    sub = dem.add_subparsers(dest="dem_command", parser_class=type(dem))
    sub.required = True

    p = sub.add_parser("prepare", help="pour, flow at 24 deg, settle at 8 deg; write a packing .npz "
                       "(--open: the laboratory's open chute, filled at 14.3 deg)")
    flag(p, "--h", None, "layer thickness [d]", default=H_OVER_D)
    _packing_flags(p)
    p.add_argument("--open", action="store_true", help="an open chute of length --lx [d] (closed rough upper wall, "
                   "open lower end, gate closed while filling): pour, then settle at --fill-angle; for "
                   "dem run --protocol erosion")
    p.add_argument("--fill-angle", type=float, default=None,
                   help=f"only with --open: the layer settles at this angle [deg] (default {LAB_THETA0_DEG:g}, "
                   "the paper's)")
    p.add_argument("--out", required=True, help="packing file (.npz)")
    p.set_defaults(func=reporting_blowups(cmd_prepare))

    r = sub.add_parser("run", help="start, stop or steady run from a packing, or an ensemble of packings as one "
                       "program (exit 3 if it blows up)")
    r.add_argument("packing", nargs="+", help="packing file(s) of dem prepare; several (packings of one thickness "
                   "and L_x, other seeds) run as one vmapped ensemble: result.json holds each member's values and "
                   "their mean and spread, OUT/p<k>/ each member's timeseries, profiles and final state")
    flag(r, "--protocol", None, "start, stop, steady, or erosion (an open chute's laboratory protocol: tilt "
          "from --angle, hold at detection, run until the camera's u_top < --u-stop)", type=str, default="steady")
    flag(r, "--rate", "rate_deg_s", "|theta_dot| [deg/s]")
    r.add_argument("--ut", type=float, default=None,
                   help=f"threshold [m/s] (default: start {START_U_T:g}, stop {STOP_U_DEM:g})")
    r.add_argument("--angle", type=float, default=None,
                   help=f"initial angle [deg] (default: start {START_THETA0_DEG:g}, stop and steady "
                   f"{STOP_THETA0_DEG:g})")
    flag(r, "--duration", "run_s", "simulated time at most [s]")
    flag(r, "--preflow", "preflow_s", "stop runs first flow at the initial angle until steady (the test of "
          "--steady-window), at most this [s]: past it the run fails (exit 2) rather than ramp from an unsteady flow")
    flag(r, "--steady-window", "steady_window_s", "steadiness test of the pre-flow: drift of u_top between the "
          "halves of this trailing window < --steady-tol [s]; 0: no test, flow for exactly --preflow")
    flag(r, "--preflow-min", "preflow_min_s", "the pre-flow flows at least this long [s]")
    flag(r, "--steady-tol", "steady_tol", "max relative drift of u_top (steadiness test)")
    r.add_argument("--window", type=float, default=None,
                   help="u_top averaging window of the detection [s]; given, at most --duration (default "
                   f"{DEFAULTS.window_s:g}: over a shorter run, the mean of the run so far)")
    r.add_argument("--u-stop", type=float, default=None,
                   help=f"erosion only: the run ends when the camera's u_top falls to this [m/s], below --ut "
                   f"(default {dem_open.U_STOP:g})")
    r.add_argument("--camera", type=float, default=None,
                   help="erosion only: camera window centre from the upper wall [d] (default: the packing's, L/2)")
    r.add_argument("--camera-width", type=float, default=None,
                   help="erosion only: camera window width [d] (default: the packing's, L/5)")
    law_flags(r, of_packing=True)
    flag(r, "--checkpoint-every", None, "checkpoint every this many wall seconds", default=120.0)
    r.add_argument("--snapshot-every", type=float, default=None,
                   help="simulated seconds (extended XYZ), taken after whole chunks: at least one chunk")
    r.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.npz, which records the "
                   "run's protocol, parameters and the packing (kind and content hash): a resume with other "
                   "values exits 2 naming the first difference. May change: --checkpoint-every, "
                   "--snapshot-every, --quiet (bookkeeping, not the run), a longer --duration of a ramp (start, "
                   "stop, erosion: it continues as it would have; a steady run's window is the second half of its "
                   "duration) and a larger --preflow (to continue a stop run whose pre-flow was not steady in "
                   "time); --stiffness-scale, --dt, --camera, --camera-width left out: the checkpoint's")
    r.add_argument("--float32", action="store_true", help="single precision (needs a stiffness scale >= "
                   f"{FLOAT32_MIN_STIFFNESS:g}: --stiffness-scale, or the packing's). Faster, but biased at "
                   "stiffness / 100: steady u_top 2 %% lower and start angles 0.4 deg lower than float64, the "
                   "default (studies/dem_precision)")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--out", required=True, help="output directory")
    r.set_defaults(func=reporting_blowups(cmd_run))

    pl = sub.add_parser("plot", help="u_top(theta), u_top(t), profiles as PNG")
    pl.add_argument("run")
    pl.set_defaults(func=cmd_plot)

    f = sub.add_parser("flow-curve", help="steady runs over angles x thicknesses -> runs.csv, local.csv")
    _campaign_flags(f)
    flag(f, "--angle", None, "angles [deg]", type=numbers("angle"), default=CAMPAIGN_ANGLES)
    flag(f, "--until-steady", "until_steady_s", "> 0: every angle flows until steady by the drift test and the "
          "momentum balance (|dU/dt| / (g cos theta) < 0.005, U the layer's mean velocity) over the trailing "
          "--steady-window, at most this [s], then is measured over --duration; 0: --duration per angle from its "
          "start")
    f.add_argument("--rates", type=numbers("rates"), default=None,
                   help="also start/stop ramps at these rates [deg/s] -> angles.csv")
    f.set_defaults(func=reporting_blowups(cmd_flow_curve))

    a = sub.add_parser("angles", help="start/stop ramps of several packings -> angles.csv")
    _campaign_flags(a)
    flag(a, "--rates", None, "ramp rates [deg/s]", type=numbers("rates"), default=CAMPAIGN_RATES)
    flag(a, "--theta-top", "theta_top_deg", "stop ramps start from steady flow here [deg]")
    flag(a, "--theta0", "start_theta0_deg", "start ramps start at rest here [deg]")
    a.set_defaults(func=reporting_blowups(cmd_angles))

    lammps.register(sub)
