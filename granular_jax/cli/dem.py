"""``granular-jax dem prepare|run|plot``: the DEM command line.

The root CLI calls :func:`register` on its subparsers; ``python -m granular_jax.dem.cli``
works standalone. Bad input raises ``ValueError`` (one line naming the parameter) before
anything is written; :func:`main` prints it and returns 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from .._checks import check_choice, check_nonnegative, check_positive, check_range

PROTOCOLS = ("start", "stop", "steady")


def _x64(args):
    import jax
    if not getattr(args, "float32", False):
        jax.config.update("jax_enable_x64", True)


def _check_outdir(path: str, name="out"):
    if not path:
        raise ValueError(f"{name} must be a path")
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise ValueError(f"{name}: directory {parent!r} does not exist")


def cmd_prepare(args) -> int:
    from .prepare import check_geometry
    from .system import check_dt_ratio
    check_geometry(args.h, args.lx)
    check_positive("stiffness-scale", args.stiffness_scale)
    check_dt_ratio(args.dt)
    for n in ("pour_s", "flow_s", "settle_s"):
        check_positive(n.replace("_", "-"), getattr(args, n), "s")
    if args.seed < 0:
        raise ValueError(f"seed must be >= 0, got {args.seed}")
    _check_outdir(args.out)
    _x64(args)
    import dataclasses

    import jax.numpy as jnp

    from ..params import Contact, Material
    from .io import save_state
    from .prepare import prepare
    from .system import Law, Units
    mat, con = Material(), Contact()
    law = Law.from_si(con, mat, args.dt, args.stiffness_scale)
    sim, info = prepare(args.h, args.lx, args.seed, law, Units.of(mat), pour_s=args.pour_s, flow_s=args.flow_s,
                        settle_s=args.settle_s, dtype=jnp.float32 if args.float32 else jnp.float64,
                        log=lambda m: print(m, file=sys.stderr))
    meta = dict(info, material=dataclasses.asdict(mat) if dataclasses.is_dataclass(mat) else _fields(mat),
                contact=_fields(con), stiffness_scale=args.stiffness_scale, dt_over_tcol=args.dt,
                phi_ref=float(mat.phi))
    out = args.out if args.out.endswith(".npz") else args.out + ".npz"
    save_state(out, sim, meta, kind="packing")
    print(f"wrote {out}: {info['n_mobile']} grains, h = {args.h:g} d, lx = {args.lx:g} d")
    return 0


def _fields(mod) -> dict:
    import dataclasses
    return {f.name: float(getattr(mod, f.name)) for f in dataclasses.fields(mod)}


def _validate_run(args):
    check_choice("protocol", args.protocol, PROTOCOLS)
    check_positive("rate", args.rate, "deg/s")
    check_positive("duration", args.duration, "s")
    check_range("angle", args.angle, -90, 90, "deg")
    if args.ut is not None:
        (check_nonnegative if args.protocol == "stop" else check_positive)("ut", args.ut, "m/s")
    if args.stiffness_scale is not None:
        check_positive("stiffness-scale", args.stiffness_scale)
    if args.dt is not None:
        from .system import check_dt_ratio
        check_dt_ratio(args.dt)
    check_positive("checkpoint-every", args.checkpoint_every, "s")
    check_positive("window", args.window, "s")
    check_nonnegative("preflow", args.preflow, "s")
    if args.snapshot_every is not None:
        check_positive("snapshot-every", args.snapshot_every, "s")
    _check_outdir(args.out)
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"out: {args.out!r} exists and is not a directory")
    from .io import read_npz
    read_npz(args.packing)  # raises a one-line ValueError if not a packing
    if args.resume and not os.path.isfile(os.path.join(args.out, "checkpoint.npz")):
        raise ValueError(f"resume: no checkpoint.npz in {args.out!r}")


def cmd_run(args) -> int:
    _validate_run(args)
    _x64(args)
    import jax.numpy as jnp
    from tqdm import tqdm

    from .. import __version__
    from ..protocol import STOP_U_DEM, START_U_T, Protocol
    from .io import load_sim, profile_sums_from, save_state, write_csv, write_json, write_xyz
    from .runs import BlowUpError, advance, constant_angle, detect, series_si, steady_measure

    dtype = jnp.float32 if args.float32 else jnp.float64
    os.makedirs(args.out, exist_ok=True)
    ck = os.path.join(args.out, "checkpoint.npz")
    thr = args.ut if args.ut is not None else (START_U_T if args.protocol == "start" else STOP_U_DEM)
    if args.protocol == "start":
        ramp_p = Protocol.start(args.rate, thr, 8.0 if args.angle == 24.0 else args.angle)
    elif args.protocol == "stop":
        ramp_p = Protocol.stop(args.rate, thr, args.angle)
    else:
        ramp_p = constant_angle(args.angle)
    # stages: stop runs first flow steadily at the start angle for --preflow seconds
    stages = (["preflow", "ramp"] if args.protocol == "stop" and args.preflow > 0 else ["ramp"])
    stage = 0
    prev_series = {}
    if args.resume:
        sim, meta, arr = load_sim(ck, dtype=dtype, exact=True)
        stage = int(meta["run_stage"])
        prev_series = {k[2:]: list(np.asarray(v)[None]) for k, v in arr.items() if k.startswith("x_")}
        resume_sums = profile_sums_from(arr)
        wall_used = float(meta.get("wall_s", 0.0))
    else:
        sim, meta, _ = load_sim(args.packing, dtype=dtype, stiffness_scale=args.stiffness_scale,
                                dt_over_tcol=args.dt)
        wall_used = 0.0
        resume_sums = None
    if args.stiffness_scale is not None:
        meta["stiffness_scale"] = args.stiffness_scale
    if args.dt is not None:
        meta["dt_over_tcol"] = args.dt
    params = dict(protocol=args.protocol, rate_deg_s=args.rate, threshold_m_s=thr, angle_deg=args.angle,
                  duration_s=args.duration, preflow_s=args.preflow, window_s=args.window, packing=args.packing,
                  stiffness_scale=meta["stiffness_scale"], dt_over_tcol=meta["dt_over_tcol"],
                  float32=bool(args.float32))
    t_wall0 = time.time()
    last_ck = [time.time()]
    xyz = os.path.join(args.out, "snapshots.xyz")
    if not args.resume and os.path.exists(xyz):
        os.remove(xyz)
    next_snap = [0.0]
    result = dict(parameters=params, version=__version__, packing_meta={k: meta[k] for k in meta
                                                                         if k not in ("capacities",)})
    pbar = tqdm(total=None, unit="chunk", disable=args.quiet, file=sys.stderr)

    def checkpoint(s, st_idx):
        m = dict(meta, run_stage=st_idx, wall_s=wall_used + time.time() - t_wall0, run=params)
        extra = {k: np.concatenate(v, 0) for k, v in s.series.items()}
        save_state(ck, s, m, kind="checkpoint", extra=extra)

    def on_chunk(s, ser, st_idx):
        pbar.update(1)
        ss = series_si(s)
        pbar.set_postfix(t=f"{ss['t'][-1]:.3f}s", theta=f"{ss['theta'][-1]:.2f}", u_top=f"{ss['u_top'][-1]:.4f}")
        if args.snapshot_every is not None and s.time_s >= next_snap[0]:
            write_xyz(xyz, s, s.time_s)
            next_snap[0] = s.time_s + args.snapshot_every
        if time.time() - last_ck[0] >= args.checkpoint_every:
            checkpoint(s, st_idx)
            last_ck[0] = time.time()

    try:
        for st_idx in range(stage, len(stages)):
            name = stages[st_idx]
            if st_idx != stage or not args.resume:
                sim.protocol = constant_angle(args.angle) if name == "preflow" else ramp_p
                sim.state = sim.state.__class__(sim.state.pos, sim.state.vel, sim.state.omega, sim.state.force,
                                                sim.state.torque, sim.state.contacts, jnp.zeros((), jnp.int32),
                                                sim.state.n_sliding)
                sim.series, sim.chunk = {}, 0
            else:
                sim.protocol = constant_angle(args.angle) if name == "preflow" else ramp_p
                sim.series = prev_series
            cb = (lambda s, ser, i=st_idx: on_chunk(s, ser, i))
            dur = args.preflow if name == "preflow" else args.duration
            # stages run by simulated time (step counter reset per stage), not by chunk count
            remaining = max(0.0, dur - sim.time_s)
            if name == "ramp" and args.protocol in ("start", "stop"):
                def done(s):
                    first, _, _ = detect(s, args.window)
                    return bool(np.all(first >= 0)) or abs(s.theta_deg()) > 80
                if remaining > 0:
                    advance(sim, duration_s=remaining, on_chunk=cb, stop_when=done)
            elif name == "ramp":
                # window: the second half of the stage; a resume continues its profile sums
                res = steady_measure(sim, remaining, window_start_s=0.5 * dur, on_chunk=cb,
                                     sums=resume_sums if args.resume and st_idx == stage else None)
                result.update({k: v for k, v in res.items() if k not in ("profiles", "sums")})
                if "profiles" in res:
                    write_csv(os.path.join(args.out, "profiles.csv"), _profiles_si(res["profiles"], sim))
            elif remaining > 0:
                advance(sim, duration_s=remaining, on_chunk=cb)
            if name == "preflow":
                ss = series_si(sim)
                result["preflow_u_top_m_s"] = float(np.mean(ss["u_top"][len(ss["u_top"]) // 2:]))
    except BlowUpError as e:
        pbar.close()
        raise SystemExit(f"error: {e} (last good checkpoint: {ck if os.path.exists(ck) else 'none'})") from None
    pbar.close()
    ss = series_si(sim)
    write_csv(os.path.join(args.out, "timeseries.csv"), ss)
    if args.protocol in ("start", "stop"):
        first, uw, _ = detect(sim, args.window)
        key = "theta_start_deg" if args.protocol == "start" else "theta_stop_deg"
        f = int(first[0])
        result[key] = float(ss["theta"][f]) if f >= 0 else None
        result["detected"] = f >= 0
        result["t_detect_s"] = float(ss["t"][f]) if f >= 0 else None
    result["simulated_s"] = float(ss["t"][-1])
    result["wall_s"] = wall_used + time.time() - t_wall0
    result["n_reallocations"] = sim.n_realloc
    save_state(os.path.join(args.out, "final.npz"), sim, dict(meta, run=params), kind="packing")
    checkpoint(sim, len(stages) - 1)
    write_json(os.path.join(args.out, "result.json"), result)
    print(f"wrote {args.out}: " + ", ".join(f"{k} = {result[k]}" for k in
                                             ("theta_start_deg", "theta_stop_deg", "u_top_m_s") if k in result))
    return 0


def _profiles_si(p, sim):
    u = sim.units
    out = dict(z_m=p["z"] * u.length, phi=p["phi"], u_m_s=p["u"] * u.velocity,
               shear_rate_1_s=p["shear_rate"] / u.time)
    for k in ("sigma_xz", "sigma_zz", "sigma_xz_kinetic", "sigma_zz_kinetic", "sigma_xz_contact",
              "sigma_zz_contact", "weight_above"):
        out[k + "_pa"] = p[k] * u.stress
    out["I"] = p["I"]
    out["mu"] = p["mu"]
    return out


def cmd_plot(args) -> int:
    if not os.path.isdir(args.run) or not os.path.isfile(os.path.join(args.run, "timeseries.csv")):
        raise ValueError(f"run: {args.run!r} is not a DEM run directory (no timeseries.csv)")
    from .plot import plot_run
    paths = plot_run(args.run)
    print("wrote " + ", ".join(paths))
    return 0


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``dem`` with ``prepare``, ``run``, ``plot`` to a root parser's subparsers."""
    dem = subparsers.add_parser("dem", help="2D frictional DEM of the periodic chute")
    sub = dem.add_subparsers(dest="dem_command")
    sub.required = True
    p = sub.add_parser("prepare", help="pour, flow at 24 deg, settle at 8 deg; write a packing .npz")
    p.add_argument("--h", type=float, default=20.0, help="layer thickness [d] (mass / (rho phi d L_x))")
    p.add_argument("--lx", type=float, default=40.0, help="period in x [d]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stiffness-scale", type=float, default=100.0, help="divide k_n, k_t by this")
    p.add_argument("--dt", type=float, default=0.1, help="time step [t_col]")
    p.add_argument("--pour-s", type=float, default=0.5)
    p.add_argument("--flow-s", type=float, default=1.0)
    p.add_argument("--settle-s", type=float, default=1.0)
    p.add_argument("--float32", action="store_true")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_prepare)
    r = sub.add_parser("run", help="start, stop or steady run from a packing")
    r.add_argument("packing")
    r.add_argument("--protocol", default="steady")
    r.add_argument("--rate", type=float, default=1.0, help="|theta_dot| [deg/s]")
    r.add_argument("--ut", type=float, default=None, help="threshold [m/s] (start 0.1, stop 7e-4)")
    r.add_argument("--angle", type=float, default=24.0, help="steady angle / stop start angle [deg]")
    r.add_argument("--duration", type=float, default=5.0, help="max simulated time [s]")
    r.add_argument("--preflow", type=float, default=0.5, help="stop runs: steady flow first [s]")
    r.add_argument("--window", type=float, default=0.01, help="u_top averaging window for detection [s]")
    r.add_argument("--stiffness-scale", type=float, default=None)
    r.add_argument("--dt", type=float, default=None, help="time step [t_col]")
    r.add_argument("--checkpoint-every", type=float, default=120.0, help="wall seconds")
    r.add_argument("--snapshot-every", type=float, default=None, help="simulated seconds (extended XYZ)")
    r.add_argument("--resume", action="store_true")
    r.add_argument("--float32", action="store_true")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--out", required=True)
    r.set_defaults(func=cmd_run)
    pl = sub.add_parser("plot", help="u_top(theta), u_top(t), profiles as PNG")
    pl.add_argument("run")
    pl.set_defaults(func=cmd_plot)
    from .flowcurve import register as register_flowcurve
    register_flowcurve(sub)
    return dem


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="granular-jax")
    sub = parser.add_subparsers(dest="command")
    sub.required = True
    register(sub)
    return parser


def main(argv=None) -> int:
    """Standalone entry: ``python -m granular_jax.dem.cli [dem] prepare|run|plot ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("prepare", "run", "plot"):
        argv = ["dem"] + argv
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as e:
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
