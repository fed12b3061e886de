"""The flags the DEM commands share (``dem run``, ``dem lammps export``, the campaigns) and
their checks: every default is a field of :class:`granular_jax.dem.settings.Settings`."""

from __future__ import annotations

import sys

from .._checks import check_choice, check_nonnegative, check_positive, check_range
from ..dem.errors import BlowUpError
from ..dem.files import _law_from_meta
from ..dem.settings import Settings
from ..dem.system import FLOAT32_MIN_STIFFNESS, Units
from ..params import Material
from ..protocol import KINDS, START_THETA0_DEG, STOP_THETA0_DEG, default_threshold
from .common import EXIT_BLOWUP

DEFAULTS = Settings()


def flag(p, name: str, field: str | None, help: str, *, type=float, default=None) -> None:
    """One flag whose default is the Settings field ``field`` (or ``default``), stated in its help."""
    value = getattr(DEFAULTS, field) if field is not None else default
    shown = f"{value:g}" if isinstance(value, float) else value
    p.add_argument(name, type=type, default=value, help=f"{help} (default {shown})")


def law_flags(p, *, of_packing: bool = False) -> None:
    """--stiffness-scale and --dt; ``of_packing`` (dem run): default None, the packing's own."""
    flags = (("--stiffness-scale", "stiffness_scale", "divide k_n, k_t by this (gamma by its square root)"),
             ("--dt", "dt_over_tcol", "time step [t_col]"))
    for name, field, text in flags:
        if of_packing:
            p.add_argument(name, type=float, default=None, help=f"{text} (default: the packing's)")
        else:
            flag(p, name, field, text)


def run_kind(args) -> tuple[str, float, float]:
    """(protocol name, initial angle [deg], threshold [m/s]) of the flags --protocol, --angle,
    --rate, --ut, checked: --angle defaults to 8 deg for a start run, 24 deg otherwise (the
    Protocol itself is made once float64 is on: its leaves are arrays of the run's precision)."""
    check_choice("protocol", args.protocol, KINDS)
    angle = args.angle if args.angle is not None else (
        START_THETA0_DEG if args.protocol == "start" else STOP_THETA0_DEG)
    check_range("angle", angle, -90, 90, "deg")
    check_positive("rate", args.rate, "deg/s")
    if args.ut is not None:
        (check_nonnegative if args.protocol == "stop" else check_positive)("ut", args.ut, "m/s")
    thr = args.ut if args.ut is not None else default_threshold("start" if args.protocol == "start" else "stop",
                                                                 dem=True)
    return args.protocol, angle, thr


def reporting_blowups(cmd):
    """``cmd(args)`` that reports a :class:`~granular_jax.dem.errors.BlowUpError` as one line
    ``granular-jax: error: ...`` on stderr and returns :data:`~granular_jax.cli.common.EXIT_BLOWUP`."""
    def run(args) -> int:
        try:
            return cmd(args)
        except BlowUpError as e:
            print(f"granular-jax: error: {(str(e).splitlines() or ['BlowUpError'])[0]}", file=sys.stderr)
            return EXIT_BLOWUP
    run.__doc__, run.__name__ = cmd.__doc__, cmd.__name__
    return run


def check_float32(float32: bool, stiffness_scale, where: str = "") -> None:
    """--float32 needs a stiffness scale >= FLOAT32_MIN_STIFFNESS (see granular_jax.dem.system)."""
    if float32 and float(stiffness_scale) < FLOAT32_MIN_STIFFNESS:
        raise ValueError(f"stiffness-scale: --float32 needs --stiffness-scale >= {FLOAT32_MIN_STIFFNESS:g} (the "
                         f"overlaps are rounding noise in single precision below it), got {float(stiffness_scale):g}"
                         + where)


def window_of(args) -> float:
    """--window: as given (checked: at most --duration), or the default (None: over a run
    shorter than it, the detection averages the run so far, as it always has)."""
    if args.window is None:
        args.window = DEFAULTS.window_s
    else:
        check_positive("window", args.window, "s")
        check_window(args.window, args.duration)
    return args.window


def check_window(window_s: float, duration_s: float) -> None:
    if float(window_s) > float(duration_s):
        raise ValueError(f"window: the detection window {float(window_s):g} s is longer than the run "
                         f"(--duration {float(duration_s):g} s)")


def check_kind(packing: str, meta: dict, protocol: str, what: str = "--protocol") -> None:
    """An open-chute packing runs only the erosion protocol, a periodic one every other."""
    is_open = "open_end" in meta
    if is_open and protocol != "erosion":
        raise ValueError(f"packing: {packing!r} is an open chute (dem prepare --open): it runs only "
                         f"--protocol erosion, not {what} {protocol}")
    if not is_open and protocol == "erosion":
        raise ValueError(f"packing: {packing!r} is a periodic chute; --protocol erosion needs an open one "
                         "(dem prepare --open)")


def check_snapshot_every(args, meta: dict) -> None:
    """Snapshots are written after whole chunks: --snapshot-every below one chunk is refused."""
    law = _law_from_meta(meta, args.stiffness_scale, args.dt)
    chunk_s = (float(law.dt) * Units.of(Material(**meta["material"])).time * int(meta["block_steps"])
               * int(meta["blocks_per_chunk"]))
    if args.snapshot_every < chunk_s * (1 - 1e-9):
        raise ValueError(f"snapshot-every: snapshots are taken after whole chunks of {chunk_s:.3g} s here, so "
                         f"{args.snapshot_every:g} s cannot be kept: give at least {chunk_s:.3g} s")


def resumed_law(args) -> dict:
    """The law flags a resume compares (None: left out, the checkpoint's)."""
    return dict(stiffness_scale=args.stiffness_scale, dt_over_tcol=args.dt, float32=bool(args.float32))
