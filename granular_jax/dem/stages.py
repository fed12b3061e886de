"""Resumable stages of a DEM campaign (the studies' campaigns: ``studies/dem_*``).

A campaign is a tree of stages: each stage starts from a copy of its parent's final state
(None for a root), runs a function ``fn(sim, on_chunk) -> (sim, info)`` and writes the end
state and ``info`` (plus wall and CPU seconds and the simulated seconds added) to
``STATE/<tag>_<name>.npz``, a record of :mod:`granular_jax.dem.files` (npz, no pickle; the
Sim by :func:`~granular_jax.dem.files.sim_record`, ``info`` in its meta). A rerun loads the
files it finds, so an interrupted campaign restarts at its first missing stage, in this or a
later session or on another machine.

A stage can also be resumed in the middle: a function marked :func:`resumable` is called as
``fn(sim, on_chunk, resumed, carry)``, and every ``checkpoint_s`` of wall time (after a chunk)
its sim with the series so far and ``carry`` (a dict the function keeps its own mid-way state
in: numbers, strings, arrays, lists, dicts and the package's modules) is written to
``STATE/<tag>_<name>.part.npz``; a rerun then calls it with that sim and carry and
``resumed=True`` (the function skips its set-up and runs what is left), and the stage ends as
the uninterrupted one would (the same chunks from the same state). The part file is removed
when the stage's file is written; its CPU time is added to the stage's.
"""

from __future__ import annotations

import os
import time

import jax

from .files import load_record, save_record, sim_from_record, sim_record
from .progress import Progress
from .series import series_si

STAGE = "stage"  # the kind of a finished stage's record
PART = "stage_part"  # ... and of a stage's mid-way checkpoint


def resumable(fn):
    """Mark a stage function ``fn(sim, on_chunk, resumed, carry) -> (sim, info)`` as resumable from
    a mid-stage checkpoint (see the module docstring)."""
    fn.resumable = True
    return fn


def write_stage(path: str, sim, info: dict) -> None:
    """A finished stage: ``sim`` (its series are not kept) and ``info``."""
    save_record(path, dict(sim=sim_record(sim), info=info), {}, kind=STAGE)


def read_stage(path: str):
    """(sim, info) of a finished stage's file (:func:`write_stage`)."""
    rec, meta = load_record(path)
    if meta["kind"] != STAGE:
        raise ValueError(f"stage: {path!r} is a {meta['kind']!r} record, not a finished stage")
    return sim_from_record(rec["sim"]), rec["info"]


def read_stage_info(path: str) -> dict:
    """The ``info`` of a finished stage's file, without restoring its Sim."""
    rec, meta = load_record(path)
    if meta["kind"] != STAGE:
        raise ValueError(f"stage: {path!r} is a {meta['kind']!r} record, not a finished stage")
    return rec["info"]


def write_part(path: str, sim, spent: dict, carry: dict) -> None:
    """A stage cut off mid-way: ``sim`` with its series (chunk by chunk), the wall and CPU
    seconds ``spent`` so far and the stage function's ``carry``."""
    series = {k: [jax.device_get(v) for v in vs] for k, vs in sim.series.items()}
    save_record(path, dict(sim=sim_record(sim), series=series, spent=spent, carry=carry), {}, kind=PART)


def read_part(path: str):
    """(sim with its series, spent, carry) of a mid-stage checkpoint (:func:`write_part`)."""
    rec, meta = load_record(path)
    if meta["kind"] != PART:
        raise ValueError(f"stage: {path!r} is a {meta['kind']!r} record, not a mid-stage checkpoint")
    series = {k: tuple(v) for k, v in rec["series"].items()}
    sim = sim_from_record(rec["sim"]).replace(series=series, chunk=len(series.get("step", ())))
    return sim, rec["spent"], rec["carry"]


class Stages:
    """``stages[name]`` -> (sim, info): loaded from its file or computed from its parent.

    tree: {name: (parent name or None, fn)}; tag prefixes the file names and the
    ``stage_<tag>_<name>: simulated ..., wall ..., cpu ...`` line printed by ``kv(key, value)``;
    total_s: {name: the simulated seconds a stage runs at most} (the progress bar's total).
    """

    def __init__(self, state_dir: str, tag: str, tree: dict, kv, quiet: bool = False, total_s=None,
                 checkpoint_s: float = 900.0):
        self.dir, self.tag, self.tree, self.kv, self.quiet = state_dir, tag, tree, kv, quiet
        self.checkpoint_s = float(checkpoint_s)  # wall seconds between mid-stage checkpoints
        self.total_s = total_s or {}
        self.cache = {}
        os.makedirs(state_dir, exist_ok=True)

    def path(self, name: str) -> str:
        """The file of stage ``name`` once it is finished."""
        return os.path.join(self.dir, f"{self.tag}_{name}.npz")

    def part_path(self, name: str) -> str:
        """The mid-stage checkpoint of stage ``name``."""
        return os.path.join(self.dir, f"{self.tag}_{name}.part.npz")

    def done(self, name: str) -> bool:
        return name in self.cache or os.path.isfile(self.path(name))

    def __getitem__(self, name: str):
        if name in self.cache:
            return self.cache[name]
        p = self.path(name)
        if os.path.isfile(p):
            self.cache[name] = read_stage(p)
            return self.cache[name]
        parent, fn = self.tree[name]
        part = self.part_path(name)
        can_resume = getattr(fn, "resumable", False)
        done, resumed, carry = dict(cpu_s=0.0, wall_s=0.0), False, {}
        if can_resume and os.path.isfile(part):
            src, done, carry = read_part(part)
            resumed = True
            self.kv(f"stage_{self.tag}_{name}_resumed", f"at {src.time_s:.4f} s simulated (from {part})")
        else:  # a copy of the parent's end
            src = sim_from_record(sim_record(self[parent][0])) if parent is not None else None
        pbar = Progress(f"{self.tag} {name}", self.total_s.get(name), disable=self.quiet)
        t0, c0 = time.perf_counter(), time.process_time()
        if can_resume:
            last = [time.perf_counter()]

            def on_chunk(s, ser):
                pbar(s, ser)
                if time.perf_counter() - last[0] >= self.checkpoint_s:
                    spent = dict(cpu_s=done["cpu_s"] + time.process_time() - c0,
                                 wall_s=done["wall_s"] + time.perf_counter() - t0)
                    write_part(part, s, spent, carry)
                    last[0] = time.perf_counter()

            sim, info = fn(src, on_chunk, resumed, carry)
        else:
            sim, info = fn(src, pbar)
        pbar.close()
        info["wall_s"] = done["wall_s"] + time.perf_counter() - t0
        info["cpu_s"] = done["cpu_s"] + time.process_time() - c0
        ser = series_si(sim)
        info["simulated_s"] = float(ser["t_s"].reshape(len(ser["t_s"]), -1)[-1, 0]) if sim.series else 0.0
        self.kv(f"stage_{self.tag}_{name}", f"simulated {info['simulated_s']:.3f} s, wall {info['wall_s']:.1f} s, "
                f"cpu {info['cpu_s']:.1f} s")
        keep = sim.replace(series={}, profile_sums=None)
        write_stage(p, keep, info)
        if os.path.isfile(part):
            os.remove(part)
        self.cache[name] = (keep, info)
        return self.cache[name]

    def timing(self, *names) -> dict:
        """Wall, CPU and simulated seconds of the stages ``names`` added up."""
        infos = [self[n][1] for n in names]
        return dict(wall_s=sum(i["wall_s"] for i in infos), cpu_s=sum(i["cpu_s"] for i in infos),
                    simulated_s=sum(i["simulated_s"] for i in infos))
