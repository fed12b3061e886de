"""The files of one DEM run around any protocol (what ``granular-jax dem run`` writes), as a harness.

:class:`RunFiles` loads the packing (or, ``resume``, the run's ``checkpoint.npz``), applies a
changed stiffness scale / time step to its meta, and per chunk (:meth:`RunFiles.on_chunk`)
drives the progress bar, an extended-XYZ snapshot every ``snapshot_every_s`` simulated
seconds and a checkpoint every ``checkpoint_every_s`` wall seconds; :meth:`RunFiles.finish`
writes ``final.npz``, the last checkpoint and ``result.json`` (last: it marks a finished
run). Files of OUT: checkpoint.npz, final.npz (:mod:`granular_jax.dem.files`),
snapshots.xyz, result.json (:func:`granular_jax.tables.write_result`).
"""

from __future__ import annotations

import os
import time

import jax.numpy as jnp

from .. import __version__
from ..tables import write_result
from .errors import BlowUpError
from .files import load_checkpoint, load_sim, save_checkpoint, save_state, write_xyz
from .progress import Progress


class RunFiles:
    """One run's directory ``out`` and its bookkeeping.

    ``packing``: the packing file the run starts from; ``resume``: continue from
    ``out/checkpoint.npz`` instead (bit for bit); ``stiffness_scale`` / ``dt_over_tcol``: None
    keeps the packing's. ``params``: the run's parameters for result.json (protocol, rate, ...),
    to which the law's stiffness_scale, dt_over_tcol and float32 are added; add the
    protocol-specific ones to :attr:`params` before :meth:`start`. :attr:`sim` is the last good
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
        else:
            self.sim, self.meta, _ = load_sim(packing, dtype=dtype, stiffness_scale=stiffness_scale,
                                              dt_over_tcol=dt_over_tcol)
            self.resume, self.wall_used = None, 0.0
        if stiffness_scale is not None:
            self.meta["stiffness_scale"] = stiffness_scale
        if dt_over_tcol is not None:
            self.meta["dt_over_tcol"] = dt_over_tcol
        self.params = dict(params, stiffness_scale=self.meta["stiffness_scale"],
                           dt_over_tcol=self.meta["dt_over_tcol"], float32=bool(float32))

    def start(self, total_s: float, desc: str) -> None:
        """Create OUT (a fresh run removes an old snapshots.xyz), start the clocks and the bar
        (``total_s`` [s] simulated at most, ``desc`` its label)."""
        os.makedirs(self.out, exist_ok=True)
        self.xyz = os.path.join(self.out, "snapshots.xyz")
        if not self.resumed and os.path.exists(self.xyz):
            os.remove(self.xyz)
        self.t_wall0 = time.time()
        self.last_ck, self.next_snap = time.time(), 0.0
        self.pbar = Progress(desc, total_s, disable=not self.progress)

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
            write_xyz(self.xyz, sim, sim.time_s)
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
        save_state(os.path.join(self.out, "final.npz"), sim, dict(self.meta, run=self.params), kind="packing")
        self.checkpoint(sim)
        write_result(os.path.join(self.out, "result.json"), out)  # last: marks a finished run
        return out
