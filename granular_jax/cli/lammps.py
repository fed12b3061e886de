"""``granular-jax dem lammps export|run|import``: the chute and protocols of ``dem run`` on LAMMPS.

``export PACKING --protocol ... --out DIR`` writes DIR/data.lmp, DIR/in.lmp, DIR/export.json
(:func:`granular_jax.dem.lammps.export`); ``run DIR [--np N]`` runs ``lmp`` there (``mpiexec -n
N`` for N > 1) with a progress bar; ``import DIR --out RUN`` writes RUN/timeseries.csv,
RUN/result.json (and RUN/profiles.csv for a steady run) as ``dem run`` does, so ``dem plot``,
the tables, ``calibrate`` and ``compare`` read LAMMPS runs unchanged. LAMMPS is the optional
extra ``granular-jax[lammps]``: without it ``run`` exits 2 naming it.
"""

from __future__ import annotations

import math
import os
import shutil

from .._checks import check_nonnegative, check_positive
from ..dem.files import _law_from_meta, read_npz
from ..dem.prepare import memory_limit
from ..dem.system import Units
from ..params import Material
from ..dem.lammps import PAIR_STYLES, LammpsError, export, import_run, run
from ..dem.system import check_dt_ratio
from ..protocol import DETECT_WINDOW_S, START_THETA0_DEG, START_U_T, STOP_THETA0_DEG, STOP_U_DEM, Protocol
from .common import check_out, enable_x64
from .dem_flags import DEFAULTS, run_kind, window_of




def cmd_export(args) -> int:
    kind, angle, thr = run_kind(args)
    check_positive("duration", args.duration, "s")
    check_nonnegative("preflow", args.preflow, "s")
    window_of(args)
    if args.stiffness_scale is not None:
        check_positive("stiffness-scale", args.stiffness_scale)
    if args.dt is not None:
        check_dt_ratio(args.dt)
    if args.snapshots < 0:
        raise ValueError(f"snapshots must be >= 0, got {args.snapshots}")
    if args.sample_every < 1:
        raise ValueError(f"sample-every must be >= 1 step, got {args.sample_every}")
    if args.restart_every < 0:
        raise ValueError(f"restart-every must be >= 0 steps (0: none), got {args.restart_every}")
    check_out(args.out)
    _, meta = read_npz(args.packing)  # one-line ValueError unless a packing whose state can run
    if "open_end" in meta:
        raise ValueError(f"packing: {args.packing!r} is an open chute (dem prepare --open): LAMMPS export takes "
                         "periodic packings (its walls and gate would be written as mobile grains)")
    _check_output_size(args, kind, meta)
    enable_x64()

    protocol = Protocol.make(kind, args.rate, thr, angle, dem=True)
    desc = export(args.packing, args.out, protocol, args.duration, preflow_s=args.preflow, window_s=args.window,
                  sample_every=args.sample_every, pair=args.pair, stiffness_scale=args.stiffness_scale,
                  dt_over_tcol=args.dt, restart_every=args.restart_every, profile_snapshots=args.snapshots)
    print(f"wrote {args.out}/data.lmp, in.lmp, export.json: {desc['n'] - desc['n_base']} grains + "
          f"{desc['n_base']} base, {desc['steps_run']} steps at most (run it: granular-jax dem lammps run "
          f"{args.out} --np 2)")
    return 0


DUMP_BYTES_PER_GRAIN = 600  # a snapshot: the atom line (9 numbers) and ~1.5 contact lines (5 numbers) per grain
RESTART_BYTES_PER_GRAIN = 200  # a LAMMPS restart file per grain (positions, velocities, springs)


def _check_output_size(args, kind: str, meta: dict) -> None:
    """Refuse, with the estimate, snapshot dumps or restart files that the disk (or, for the
    dumps that ``import`` reads whole, the memory) cannot hold, and more snapshots than steps."""
    law = _law_from_meta(meta, args.stiffness_scale, args.dt)
    dt_s = float(law.dt) * Units.of(Material(**meta["material"])).time
    n_run = int(math.ceil(float(args.duration) / dt_s - 1e-9))
    n_pre = int(math.ceil(float(args.preflow) / dt_s - 1e-9)) if kind == "stop" else 0
    n = int(meta.get("n_mobile", 0)) + int(meta["n_base"])
    dumps = 0.0
    if kind == "steady" and args.snapshots > 0:
        if args.snapshots > max(1, n_run // 2):
            raise ValueError(f"snapshots: {args.snapshots} snapshots over the second half of the run are more than "
                             f"its {n_run // 2} steps (--duration {args.duration:g} s)")
        every = max(1, n_run // (2 * int(args.snapshots)))
        dumps = (n_run - n_run // 2) / every * n * DUMP_BYTES_PER_GRAIN
        if dumps > memory_limit():
            raise ValueError(f"snapshots: {args.snapshots} snapshots of {n} grains are about {dumps / 1e9:.3g} GB of "
                             f"dumps, more than the {memory_limit() / 1e9:.3g} GB of memory import reads them into")
    restarts = (n_run + n_pre) // int(args.restart_every) if args.restart_every > 0 else 0
    need = dumps + restarts * n * RESTART_BYTES_PER_GRAIN
    where = os.path.abspath(args.out)
    while not os.path.isdir(where):
        where = os.path.dirname(where)
    free = shutil.disk_usage(where).free
    if need > free:
        name = "restart-every" if restarts * n * RESTART_BYTES_PER_GRAIN > dumps else "snapshots"
        raise ValueError(f"{name}: the run would write about {need / 1e9:.3g} GB ({restarts} restart files, "
                         f"{dumps / 1e9:.3g} GB of snapshots), more than the {free / 1e9:.3g} GB free in {where!r}")


def _check_dir(path: str, what: str) -> None:
    if not os.path.isfile(os.path.join(path, "export.json")):
        raise ValueError(f"{what}: {path!r} is not a LAMMPS export (no export.json; make one with "
                         "granular-jax dem lammps export)")


def cmd_lammps_run(args) -> int:
    _check_dir(args.dir, "dir")
    if args.np < 1:
        raise ValueError(f"np must be >= 1, got {args.np}")
    try:
        log = run(args.dir, args.np, progress=not args.quiet)
    except LammpsError as e:
        raise ValueError(str(e)) from None
    print(f"LAMMPS finished: {log} (import it: granular-jax dem lammps import {args.dir} --out RUN)")
    return 0


def cmd_import(args) -> int:
    _check_dir(args.dir, "dir")
    check_out(args.out)
    check_nonnegative("steady-window", args.steady_window, "s")
    enable_x64()
    res = import_run(args.dir, args.out, steady_window_s=args.steady_window)
    print(f"wrote {args.out}: " + ", ".join(f"{k} = {res[k]}" for k in
                                             ("theta_start_deg", "theta_stop_deg", "u_top_m_s") if k in res))
    return 0


def register(dem_subparsers) -> None:
    """Add ``lammps`` with export, run and import under ``dem``."""

    lm = dem_subparsers.add_parser("lammps", help="run the same chute and protocol on LAMMPS (extra [lammps])")
    sub = lm.add_subparsers(dest="lammps_command", parser_class=type(lm))
    sub.required = True

    e = sub.add_parser("export", help="packing + protocol -> LAMMPS data file and input script")
    e.add_argument("packing")
    e.add_argument("--protocol", default="steady", help="start, stop or steady (default steady)")
    e.add_argument("--rate", type=float, default=DEFAULTS.rate_deg_s,
                   help=f"|theta_dot| [deg/s] (default {DEFAULTS.rate_deg_s:g})")
    e.add_argument("--ut", type=float, default=None,
                   help=f"threshold [m/s] (default: start {START_U_T:g}, stop {STOP_U_DEM:g})")
    e.add_argument("--angle", type=float, default=None,
                   help=f"initial angle [deg] (default: start {START_THETA0_DEG:g}, stop and steady "
                   f"{STOP_THETA0_DEG:g})")
    e.add_argument("--duration", type=float, default=DEFAULTS.run_s,
                   help=f"simulated time at most [s] (default {DEFAULTS.run_s:g})")
    e.add_argument("--preflow", type=float, default=1.0,
                   help="stop ramps first flow at the initial angle for this long [s] (a fixed time: import "
                   "reports its steadiness; default 1)")
    e.add_argument("--window", type=float, default=None,
                   help="u_top averaging window of the detection [s]; given, at most --duration (default "
                   f"{DETECT_WINDOW_S:g})")
    e.add_argument("--sample-every", type=int, default=100, help="u_top sample interval [steps] (default 100)")
    e.add_argument("--pair", default="hooke", choices=PAIR_STYLES,
                   help="hooke: pair_style gran/hooke/history (our lever arm R; the default); granular: "
                   "pair_style granular (our spring rotation, lever arm R - delta/2)")
    e.add_argument("--stiffness-scale", type=float, default=None, help="divide k_n, k_t (default: the packing's)")
    e.add_argument("--dt", type=float, default=None, help="time step [t_col] (default: the packing's)")
    e.add_argument("--snapshots", type=int, default=50,
                   help="steady runs: snapshots over the second half for profiles.csv (default 50)")
    e.add_argument("--restart-every", type=int, default=0,
                   help="LAMMPS restart files every this many steps (>= 0; default 0: none)")
    e.add_argument("--out", required=True, help="output directory")
    e.set_defaults(func=cmd_export)

    r = sub.add_parser("run", help="run lmp in an export directory (serial or mpiexec -n NP)")
    r.add_argument("dir")
    r.add_argument("--np", type=int, default=1, help="MPI ranks (default 1)")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_lammps_run)

    i = sub.add_parser("import", help="LAMMPS output -> timeseries.csv, result.json, profiles.csv")
    i.add_argument("dir")
    i.add_argument("--steady-window", type=float, default=DEFAULTS.steady_window_s,
                   help="stop ramps: the pre-flow's steadiness is tested on its trailing window [s] "
                   f"(default {DEFAULTS.steady_window_s:g})")
    i.add_argument("--out", required=True, help="run directory to write")
    i.set_defaults(func=cmd_import)
