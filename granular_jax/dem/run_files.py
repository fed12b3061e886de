"""The files of one DEM run around any protocol (what ``granular-jax dem run`` writes), as a harness.

:class:`RunFiles` loads the packing (or, ``resume``, the run's ``checkpoint.npz``), applies a
changed stiffness scale / time step to its meta, and per chunk (:meth:`RunFiles.on_chunk`)
drives the progress bar, an extended-XYZ snapshot every ``snapshot_every_s`` simulated
seconds and a checkpoint every ``checkpoint_every_s`` wall seconds; :meth:`RunFiles.finish`
writes ``final.npz``, the last checkpoint and ``result.json`` (last: it marks a finished
run). Files of OUT: checkpoint.npz, final.npz (:mod:`granular_jax.dem.files`),
snapshots.xyz, result.json (:func:`granular_jax.tables.write_result`); for an ensemble of
packings (one vmapped batch) final.npz and snapshots.xyz are per member in ``OUT/p<k>/``.
"""

from __future__ import annotations

import os
import time

import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..tables import write_result
from .errors import BlowUpError
from .batch import batch_sims, member
from .files import (load_checkpoint, load_sim, packing_hash, read_meta, read_npz, save_checkpoint, save_state,
                    write_xyz)
from .progress import Progress

# The run's parameters (``RunFiles.params``, a checkpoint's ``meta["run"]``) as flags, in the
# order a resume compares them (the first difference is named).
FLAGS = dict(protocol="--protocol", packing_kind="the packing's kind", packing_sha256="the packing",
             float32="--float32", rate_deg_s="--rate", threshold_m_s="--ut", angle_deg="--angle",
             window_s="--window", duration_s="--duration", preflow_s="--preflow", steady_window_s="--steady-window",
             preflow_min_s="--preflow-min", steady_tol="--steady-tol", u_stop_m_s="--u-stop", camera_d="--camera",
             camera_width_d="--camera-width", stiffness_scale="--stiffness-scale", dt_over_tcol="--dt")
# What a resume may change, and why: the bookkeeping (--checkpoint-every, --snapshot-every,
# --quiet: not parameters of the run), a longer --duration of a ramp (start, stop, erosion:
# the ramp continues as it would have; a steady run's window is the second half of its
# duration, so not there) and a larger --preflow (a stop run's pre-flow limit: how a run
# that was not steady in time is continued). --stiffness-scale, --dt, --camera and
# --camera-width left out mean the checkpoint's (None below: not compared).
MAY_GROW = dict(duration_s=("start", "stop", "erosion"), preflow_s=("stop",))


def packing_identity(packing) -> dict:
    """packing_kind (open / periodic) and packing_sha256 (:func:`~granular_jax.dem.files.packing_hash`)
    of a packing file, or of a list of them (an ensemble: the kind they share, one hash each);
    each read and checked (a one-line ValueError unless a packing)."""
    if not isinstance(packing, str):
        ids = [packing_identity(p) for p in packing]
        kinds = {i["packing_kind"] for i in ids}
        if len(kinds) != 1:
            raise ValueError(f"packing: an ensemble's packings must all be periodic or all open, got {sorted(kinds)}")
        return dict(packing_kind=kinds.pop(), packing_sha256=[i["packing_sha256"] for i in ids])
    arrays, meta = read_npz(packing)
    return dict(packing_kind="open" if "open_end" in meta else "periodic", packing_sha256=packing_hash(arrays))


def check_ensemble(packings) -> None:
    """Raise a one-line ValueError naming the first packing that cannot join the first one's
    ensemble (:func:`load_ensemble`), from the files alone (call before any work)."""
    first = None
    for p in packings:
        arrays, meta = read_npz(p)
        if "open_end" in meta:
            raise ValueError(f"packing: {p!r} is an open chute: an ensemble is of periodic packings")
        key = dict(grains=int(np.shape(arrays["diameter"])[0]), base_grains=meta["n_base"], lx=meta["lx"],
                   material=meta.get("material"), contact=meta.get("contact"),
                   stiffness_scale=meta.get("stiffness_scale"), dt_over_tcol=meta.get("dt_over_tcol"))
        if first is None:
            first = (p, key)
            continue
        for k, v in key.items():
            if v != first[1][k]:
                raise ValueError(f"packing: {p!r} has {k} {v}, {first[0]!r} {first[1][k]}: an ensemble is packings "
                                 "of one thickness, period and law (other seeds)")


def load_ensemble(packings, *, dtype, stiffness_scale=None, dt_over_tcol=None):
    """(sim, meta, identity) of one packing file, or of several as one vmapped batch
    (:func:`~granular_jax.dem.batch.batch_sims`: packings of one thickness, same grain count,
    base and L_x, same material, contact law, stiffness scale and time step; a one-line
    ValueError naming the first packing that differs). ``meta`` is the first packing's."""
    paths = [packings] if isinstance(packings, str) else list(packings)
    loaded = [load_sim(p, dtype=dtype, stiffness_scale=stiffness_scale, dt_over_tcol=dt_over_tcol) for p in paths]
    ids = [dict(packing_kind="open" if "open_end" in m else "periodic", packing_sha256=packing_hash(a))
           for _, m, a in loaded]
    if len(paths) == 1:
        return loaded[0][0], loaded[0][1], ids[0]
    sim0, meta0 = loaded[0][0], loaded[0][1]
    for p, (sim, meta, _) in zip(paths[1:], loaded[1:]):
        if "open_end" in meta or "open_end" in meta0:
            raise ValueError("packing: an ensemble of open-chute packings is not supported; run them one by one")
        for key in ("material", "contact", "stiffness_scale", "dt_over_tcol"):
            if meta.get(key) != meta0.get(key):
                raise ValueError(f"packing: {p!r} has another {key} than {paths[0]!r} "
                                 f"({meta.get(key)} against {meta0.get(key)}): an ensemble shares its law")
        got, want = (sim.chute.n, sim.chute.n_base, sim.chute.lx), (sim0.chute.n, sim0.chute.n_base, sim0.chute.lx)
        if got != want:
            raise ValueError(f"packing: {p!r} has (grains, base grains, L_x) = {got}, {paths[0]!r} {want}: an "
                             "ensemble is packings of one thickness and period (different seeds)")
    sim = batch_sims([s for s, _, _ in loaded])
    return sim, dict(meta0, packings=paths), dict(packing_kind="periodic",
                                                  packing_sha256=[i["packing_sha256"] for i in ids])


def _shown(key, value) -> str:
    if key == "packing_sha256":
        return f"sha256 {str(value)[:12]}..."
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


def check_resume(checkpoint: str, packing: str, run: dict) -> None:
    """Raise a one-line ValueError naming the first difference unless ``run`` (the resumed
    run's parameters, :data:`FLAGS`' keys; None: not given, the checkpoint's) and the packing
    file ``packing`` are those the checkpoint ``checkpoint`` recorded (its ``meta["run"]``:
    protocol, parameters, the packing's kind and content hash). Reads only the files (no
    load): call before any work. :data:`MAY_GROW`: the values a resume may raise."""
    meta = read_meta(checkpoint)
    if "run_stage" not in meta:
        raise ValueError(f"resume: {checkpoint!r} is not a checkpoint of a run (no run stage)")
    old = meta.get("run") or {}
    if "packing_sha256" not in old:
        raise ValueError(f"resume: {checkpoint!r} records no packing identity (written by granular_jax "
                         f"{meta.get('version', '?')}): rerun without --resume")
    new = dict(run, **packing_identity(packing))
    protocol = old.get("protocol")
    for key, flag in FLAGS.items():
        a, b = old.get(key), new.get(key)
        if b is None or a == b:
            continue
        if key in MAY_GROW and protocol in MAY_GROW[key] and a is not None and b >= a:
            continue
        if key in ("packing_kind", "packing_sha256"):
            raise ValueError(f"resume: the packing {packing!r} ({_shown(key, b)}) is not the one the checkpoint "
                             f"{checkpoint!r} was run from ({_shown(key, a)})")
        raise ValueError(f"resume: {flag} {_shown(key, b)} differs from the checkpoint's {_shown(key, a)} "
                         f"({checkpoint!r}); resume with the checkpoint's value or rerun without --resume")


class RunFiles:
    """One run's directory ``out`` and its bookkeeping.

    ``packing``: the packing file the run starts from, or a list of them (an ensemble run as one
    vmapped batch, :func:`load_ensemble`; its per-member files go to ``out/p<k>/``); ``resume``: continue from
    ``out/checkpoint.npz`` instead (bit for bit); ``stiffness_scale`` / ``dt_over_tcol``: None
    keeps the packing's. ``params``: the run's parameters for result.json (protocol, rate, ...),
    to which the law's stiffness_scale, dt_over_tcol, float32 and the packing's identity
    (packing_kind, packing_sha256: :func:`packing_identity`) are added; add the
    protocol-specific ones to :attr:`params` before :meth:`start`. A checkpoint records them
    (``meta["run"]``); :func:`check_resume` compares a resume with them. :attr:`sim` is the last good
    state (updated after every chunk) and :attr:`resume` the checkpoint's stage data (or None).
    """

    def __init__(self, out: str, packing: str, params: dict, *, resume: bool = False, float32: bool = False,
                 stiffness_scale: float | None = None, dt_over_tcol: float | None = None,
                 checkpoint_every_s: float = 120.0, snapshot_every_s: float | None = None, progress: bool = True):
        self.out, self.resumed = out, bool(resume)
        self.checkpoint_every_s, self.snapshot_every_s, self.progress = checkpoint_every_s, snapshot_every_s, progress
        dtype = jnp.float32 if float32 else jnp.float64
        self.ck = os.path.join(out, "checkpoint.npz")
        if resume:
            self.sim, self.meta, self.resume = load_checkpoint(self.ck, dtype=dtype)
            self.wall_used = float(self.meta.get("wall_s", 0.0))
            old = self.meta.get("run") or {}
            ident = {k: old[k] for k in ("packing_kind", "packing_sha256") if k in old}
        else:
            self.sim, self.meta, ident = load_ensemble(packing, dtype=dtype, stiffness_scale=stiffness_scale,
                                                       dt_over_tcol=dt_over_tcol)
            self.resume, self.wall_used = None, 0.0
        if stiffness_scale is not None:
            self.meta["stiffness_scale"] = stiffness_scale
        if dt_over_tcol is not None:
            self.meta["dt_over_tcol"] = dt_over_tcol
        self.params = dict(params, stiffness_scale=self.meta["stiffness_scale"],
                           dt_over_tcol=self.meta["dt_over_tcol"], float32=bool(float32), **ident)

    def start(self, total_s: float, desc: str) -> None:
        """Create OUT (a fresh run removes an old snapshots.xyz), start the clocks and the bar
        (``total_s`` [s] simulated at most, ``desc`` its label)."""
        os.makedirs(self.out, exist_ok=True)
        for d in self.member_dirs():
            os.makedirs(d, exist_ok=True)
        self.xyz = [os.path.join(d, "snapshots.xyz") for d in self.member_dirs() or [self.out]]
        for path in self.xyz:
            if not self.resumed and os.path.exists(path):
                os.remove(path)
        self.t_wall0 = time.time()
        self.last_ck, self.next_snap = time.time(), 0.0
        self.pbar = Progress(desc, total_s, disable=not self.progress)

    def member_dirs(self) -> list[str]:
        """``out/p<k>/`` of each member of an ensemble (its timeseries, final state, snapshots);
        [] for a single packing."""
        return [os.path.join(self.out, f"p{k}") for k in range(len(self.meta.get("packings", [])))]

    def wall_s(self) -> float:
        """Wall seconds spent on the run, earlier sessions of a resumed run included."""
        return self.wall_used + time.time() - self.t_wall0

    def checkpoint(self, sim) -> None:
        """Write ``sim`` as OUT/checkpoint.npz (with the wall time so far and :attr:`params`)."""
        save_checkpoint(self.ck, sim, self.meta, wall_s=self.wall_s(), run=self.params)

    def on_chunk(self, sim, ser) -> None:
        """After every good chunk: the bar, a snapshot when due, a checkpoint when due."""
        self.sim = sim
        self.pbar(sim, ser)
        if self.snapshot_every_s is not None and sim.time_s >= self.next_snap:
            for k, path in enumerate(self.xyz):
                write_xyz(path, member(sim, k) if sim.batched else sim, sim.time_s)
            self.next_snap = sim.time_s + self.snapshot_every_s
        if time.time() - self.last_ck >= self.checkpoint_every_s:
            self.checkpoint(sim)
            self.last_ck = time.time()

    def blew_up(self, error: BlowUpError) -> BlowUpError:
        """The BlowUpError to raise: the last good chunk (:attr:`sim`, as the last
        :meth:`on_chunk` saw it: with a steady measurement's running sums) checkpointed,
        named in one line."""
        self.checkpoint(self.sim)
        return BlowUpError(f"{str(error).splitlines()[0]} (last good checkpoint: {self.ck})")

    def finish(self, sim, result: dict) -> dict:
        """final.npz, the last checkpoint and result.json (``parameters``, version, packing meta,
        the ``result``, wall_s) of the run that ended in ``sim``; returns what result.json holds."""
        self.sim = sim
        out = dict(parameters=self.params, version=__version__,
                   packing_meta={k: v for k, v in self.meta.items() if k != "capacities"}, **result)
        out["wall_s"] = self.wall_s()
        meta = {k: v for k, v in self.meta.items() if k != "packings"}
        if sim.batched:
            for k, (d, path) in enumerate(zip(self.member_dirs(), self.meta["packings"])):
                save_state(os.path.join(d, "final.npz"), member(sim, k), dict(meta, run=self.params, packing=path),
                           kind="packing")
        else:
            save_state(os.path.join(self.out, "final.npz"), sim, dict(meta, run=self.params), kind="packing")
        self.checkpoint(sim)
        write_result(os.path.join(self.out, "result.json"), out)  # last: marks a finished run
        return out
