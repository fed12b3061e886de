"""``granular-jax dem prepare --open`` and ``dem run --protocol erosion``: the laboratory protocol
on an open DEM chute (:mod:`granular_jax.dem.open_chute`); registered by :mod:`granular_jax.cli.dem`.

Lengths of the DEM commands are in grain diameters d: ``--lx`` of ``dem prepare --open`` is the
chute length L (the box period is L + 8 d), ``--camera`` / ``--camera-width`` the camera
window's centre (from the upper wall) and width. Files of an erosion run: ``result.json``
(theta_start_deg, theta_hold_deg, h_start/h_stop/delta_h_over_d, t_start_s, t_stop_s, the grain
accounting, the final deposit along the chute, where the motion began), ``timeseries.csv``
(the camera's u_top, h_cam_over_d, n_active, phase), ``surface_xt.csv`` (u_x and h_x on the
bins along the chute against time: the spatio-temporal picture of the paper's Fig. 5c),
``final.npz`` and ``checkpoint.npz`` (``--resume`` continues bit for bit).
"""

from __future__ import annotations

import os
import sys

from .._checks import check_nonnegative, check_positive, check_range
from ..dem.errors import BlowUpError
from ..dem.files import packing_meta, read_npz, save_state
from ..dem.open_chute import LENGTH_MIN, OpenEnd, erosion, erosion_protocol, open_series_si, prepare_open
from ..dem.run_files import RunFiles, check_resume
from ..dem.system import Units
from .dem_flags import check_float32, check_kind, check_snapshot_every, resumed_law, window_of
from ..io import write_csv
from ..params import Contact, Material
from ..protocol import LAB_THETA0_DEG
from ..tables import write_timeseries
from .common import check_out, enable_x64

U_STOP = 0.005  # m/s: the default --u-stop of an erosion run


def cmd_prepare_open(args, st, out: str) -> int:
    """Pour and settle at --fill-angle with the gate closed (:func:`~granular_jax.dem.open_chute.prepare_open`)."""
    fill = LAB_THETA0_DEG if args.fill_angle is None else args.fill_angle
    check_range("fill-angle", fill, 0.0, 60.0, "deg")
    if st.lx < LENGTH_MIN:
        raise ValueError(f"lx (the open chute's length) must be >= {LENGTH_MIN:g} d, got {st.lx:g}")
    enable_x64(not st.float32)

    mat, con = Material(), Contact()
    sim, info = prepare_open(args.h, st.lx, st.seed, st.law(mat, con), Units.of(mat), pour_s=st.pour_s,
                             settle_s=st.settle_s, theta_deg=fill, dtype=st.dtype,
                             log=lambda m: print(m, file=sys.stderr))
    save_state(out, sim, packing_meta(dict(info, rest_deg=fill), mat, con, st.stiffness_scale,
                                      st.dt_over_tcol), kind="packing")
    print(f"wrote {out}: open chute, {info['n_mobile']} grains, h = {args.h:g} d, L = {st.lx:g} d, "
          f"camera h = {info['h_cam_over_d']:.2f} d")
    return 0


def _validate(args):

    check_positive("rate", args.rate, "deg/s")
    ut = 0.1 if args.ut is None else args.ut
    check_positive("ut", ut, "m/s")
    if args.u_stop is None:
        args.u_stop = U_STOP
    check_positive("u-stop", args.u_stop, "m/s")
    if args.u_stop >= ut:
        raise ValueError(f"u-stop: the run ends when u_top falls to {args.u_stop:g} m/s, which must be below the "
                         f"detection threshold --ut {ut:g} m/s")
    check_positive("duration", args.duration, "s")
    window_of(args)
    check_positive("checkpoint-every", args.checkpoint_every, "s")
    if args.snapshot_every is not None:
        check_positive("snapshot-every", args.snapshot_every, "s")
    if args.camera is not None:
        check_nonnegative("camera", args.camera, "d")
    if args.camera_width is not None:
        check_positive("camera-width", args.camera_width, "d")
    if args.float32 and args.stiffness_scale is not None:
        check_float32(True, args.stiffness_scale)
    check_out(args.out)
    _, meta = read_npz(args.packing)
    check_kind(args.packing, meta, "erosion")
    if args.float32 and args.stiffness_scale is None:
        check_float32(True, meta["stiffness_scale"], " (the packing's; give --stiffness-scale)")
    if args.snapshot_every is not None:
        check_snapshot_every(args, meta)
    OpenEnd.from_meta(meta["open_end"]).with_camera(args.camera, args.camera_width)  # inside the chute
    theta0 = args.angle if args.angle is not None else float(meta.get("fill_deg", 14.3))
    check_range("angle", theta0, -90, 90, "deg")
    if args.resume:
        ck = os.path.join(args.out, "checkpoint.npz")
        if not os.path.isfile(ck):
            raise ValueError(f"resume: no checkpoint.npz in {args.out!r}")
        check_resume(ck, args.packing, dict(erosion_params(args, ut, theta0), **resumed_law(args)))
    return ut, meta


def erosion_params(args, ut: float, theta0: float) -> dict:
    """The parameters of an erosion run (result.json's, a checkpoint's ``meta["run"]``), camera
    and length besides (None where left out: the packing's, or on a resume the checkpoint's)."""
    return dict(protocol=args.protocol, rate_deg_s=args.rate, window_s=args.window, duration_s=args.duration,
                packing=args.packing, threshold_m_s=ut, u_stop_m_s=args.u_stop, angle_deg=theta0,
                camera_d=args.camera, camera_width_d=args.camera_width)


def cmd_run_erosion(args) -> int:
    """``dem run PACKING --protocol erosion``: :func:`granular_jax.dem.open_chute.erosion`."""
    ut, pmeta = _validate(args)
    theta0 = args.angle if args.angle is not None else float(pmeta.get("fill_deg", 14.3))
    check_range("angle", theta0, -90, 90, "deg")
    enable_x64(not args.float32)

    run = RunFiles(args.out, args.packing, dict(protocol=args.protocol, rate_deg_s=args.rate, window_s=args.window,
                                                duration_s=args.duration, packing=args.packing),
                   resume=args.resume, float32=args.float32, stiffness_scale=args.stiffness_scale, dt_over_tcol=args.dt,
                   checkpoint_every_s=args.checkpoint_every, snapshot_every_s=args.snapshot_every,
                   progress=not args.quiet)
    if run.resume is None:
        run.sim = run.sim.replace(open_end=run.sim.open_end.with_camera(args.camera, args.camera_width))
    sim = run.sim
    oe = sim.open_end
    run.params.update(threshold_m_s=ut, u_stop_m_s=args.u_stop, angle_deg=theta0, camera_d=oe.camera,
                      camera_width_d=oe.window, length_d=oe.length)
    run.start(args.duration, f"dem run {args.protocol}")
    try:
        sim, res = erosion(sim, erosion_protocol(args.rate, ut, theta0), args.u_stop, args.duration,
                           window_s=args.window, on_chunk=run.on_chunk, resume=run.resume)
    except BlowUpError as e:
        raise run.blew_up(e) from None
    finally:
        run.pbar.close()
    s = open_series_si(sim)
    write_timeseries(os.path.join(args.out, "timeseries.csv"),
                     {k: s[k] for k in ("t_s", "theta_deg", "u_top_m_s", "ke_j", "n_sliding", "z_max_m",
                                        "h_cam_over_d", "n_active", "phase")})
    xt = {"t_s": s["t_s"]}
    for k in range(oe.n_xbins):
        xt[f"u_x{k}_m_s"] = s["u_x_m_s"][:, k]
    for k in range(oe.n_xbins):
        xt[f"h_x{k}_over_d"] = s["h_x_over_d"][:, k]
    write_csv(os.path.join(args.out, "surface_xt.csv"), xt)
    run.finish(sim, res)
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    print(f"wrote {args.out}: theta_start_deg = {fmt(res['theta_start_deg'])}, h_start = "
          f"{res['h_start_over_d']:.2f} d, h_stop = {fmt(res['h_stop_over_d'])} d, removed {res['n_removed']} of "
          f"{res['n_initial']} grains" + ("" if res["stopped"] else " (not stopped within --duration)"))
    return 0
