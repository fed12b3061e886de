"""Resumable stages of a DEM campaign (shared by ``dem_stiffness.py`` and ``dem_fig3.py``).

A campaign is a tree of stages: each stage starts from a copy of its parent's final state
(None for a root), runs a function ``fn(sim, on_chunk) -> (sim, info)`` and pickles the end
state and ``info`` (wall and CPU seconds, simulated seconds added) to ``STATE/<tag>_<name>.pkl``.
A rerun loads the pickles it finds, so an interrupted campaign restarts at its first missing
stage; the pickles are plain numpy (no jax objects) and small enough to commit, so a campaign
can go on in a later session or on another machine.

A stage can also be resumed in the middle: a function marked :func:`resumable` is called as
``fn(sim, on_chunk, resumed, carry)``, and every ``checkpoint_s`` of wall time (after a chunk)
its sim with the series so far and ``carry`` (a dict the function keeps its own mid-way state
in, picklable) is pickled to ``STATE/<tag>_<name>.part.pkl``; a rerun then calls it with that
sim and carry and ``resumed=True`` (the function skips its set-up and runs what is left), and the
stage ends as the uninterrupted one would (the same chunks from the same state). The part file
is removed when the stage's pickle is written; its CPU time is added to the stage's.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import time


def snapshot(sim) -> dict:
    """A picklable copy of a (batched) Sim: arrays, modules and the contact history."""
    import jax
    import numpy as np

    from granular_jax.dem.neighbors import History, capacities

    st, c = sim.state, sim.state.contacts
    get = jax.device_get
    return dict(pos=get(st.pos), vel=get(st.vel), omega=get(st.omega), force=get(st.force),
                torque=get(st.torque), n_sliding=get(st.n_sliding), step=int(np.asarray(st.step).reshape(-1)[0]),
                chute=get(sim.chute), law=get(sim.law), protocol=get(sim.protocol), units=sim.units,
                history=get(History(c.nbrs.idx, c.shear, c.bi, c.bk, c.bshear)),
                capacities=capacities(c), skin=sim.skin, block_steps=sim.block_steps,
                blocks_per_chunk=sim.blocks_per_chunk, max_block_steps=sim.max_block_steps,
                schedule=sim.schedule, open_end=sim.open_end)


def restore(d: dict):
    """The Sim of :func:`snapshot`, bit for bit (forces, step counter and capacities included)."""
    import jax
    import jax.numpy as jnp

    from granular_jax.dem.runs import new_sim

    j = lambda x: jax.tree_util.tree_map(jnp.asarray, x)  # noqa: E731
    sim = new_sim(jnp.asarray(d["pos"]), jnp.asarray(d["vel"]), jnp.asarray(d["omega"]), j(d["chute"]),
                  j(d["law"]), j(d["protocol"]), d["units"], skin=d["skin"], block_steps=d["block_steps"],
                  blocks_per_chunk=d["blocks_per_chunk"], schedule=d["schedule"], history=j(d["history"]),
                  step=d["step"], max_block_steps=d["max_block_steps"], min_capacity=d["capacities"],
                  exact_capacity=True, force=d["force"], torque=d["torque"], n_sliding=d["n_sliding"])
    sim.open_end = d.get("open_end")
    return sim


def _dump(path: str, obj) -> None:
    """Pickle ``obj`` to ``path`` through a temporary file (never a half-written pickle)."""
    with open(path + ".tmp", "wb") as f:
        pickle.dump(obj, f)
    os.replace(path + ".tmp", path)


def resumable(fn):
    """Mark a stage function ``fn(sim, on_chunk, resumed, carry) -> (sim, info)`` as resumable from
    a mid-stage checkpoint (see the module docstring)."""
    fn.resumable = True
    return fn


class Stages:
    """``stages[name]`` -> (sim, info): loaded from its pickle or computed from its parent.

    tree: {name: (parent name or None, fn)}; tag prefixes the pickle names and the
    ``stage_<tag>_<name>: simulated ..., wall ..., cpu ...`` line printed by ``kv``.
    """

    def __init__(self, state_dir: str, tag: str, tree: dict, kv, quiet: bool = False, total_s=None,
                 checkpoint_s: float = 900.0):
        self.dir, self.tag, self.tree, self.kv, self.quiet = state_dir, tag, tree, kv, quiet
        self.checkpoint_s = float(checkpoint_s)  # wall seconds between mid-stage checkpoints
        self.total_s = total_s or {}  # name -> the simulated seconds a stage runs at most (the bar's total)
        self.cache = {}
        os.makedirs(state_dir, exist_ok=True)

    def path(self, name: str) -> str:
        return os.path.join(self.dir, f"{self.tag}_{name}.pkl")

    def done(self, name: str) -> bool:
        return name in self.cache or os.path.isfile(self.path(name))

    def __getitem__(self, name: str):
        if name in self.cache:
            return self.cache[name]
        p = self.path(name)
        if os.path.isfile(p):
            with open(p, "rb") as f:
                snap, info = pickle.load(f)
            self.cache[name] = (restore(snap), info)
            return self.cache[name]
        import jax

        from granular_jax.dem.runs import Progress, series_si

        parent, fn = self.tree[name]
        part = p[:-len(".pkl")] + ".part.pkl"
        can_resume = getattr(fn, "resumable", False)
        done, resumed, carry = dict(cpu_s=0.0, wall_s=0.0), False, {}
        if can_resume and os.path.isfile(part):
            with open(part, "rb") as f:
                snap, series, done, *rest = pickle.load(f)  # (part files before carry: 3 items)
            carry = rest[0] if rest else {}
            src = restore(snap)
            src.series = series
            src.chunk, resumed = len(series.get("step", [])), True
            self.kv(f"stage_{self.tag}_{name}_resumed", f"at {src.time_s:.4f} s simulated (from {part})")
        else:
            src = restore(snapshot(self[parent][0])) if parent is not None else None  # a copy of the parent's end
        pbar = Progress(f"{self.tag} {name}", self.total_s.get(name), disable=self.quiet)
        t0, c0 = time.perf_counter(), time.process_time()
        if can_resume:
            last = [time.perf_counter()]

            def on_chunk(s, ser):
                pbar(s, ser)
                if time.perf_counter() - last[0] >= self.checkpoint_s:
                    spent = dict(cpu_s=done["cpu_s"] + time.process_time() - c0,
                                 wall_s=done["wall_s"] + time.perf_counter() - t0)
                    _dump(part, (snapshot(s), jax.device_get(s.series), spent, carry))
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
        keep = dataclasses.replace(sim, series={}, profile_sums=None)
        _dump(p, (snapshot(keep), info))
        if os.path.isfile(part):
            os.remove(part)
        self.cache[name] = (keep, info)
        return self.cache[name]

    def timing(self, *names) -> dict:
        infos = [self[n][1] for n in names]
        return dict(wall_s=sum(i["wall_s"] for i in infos), cpu_s=sum(i["cpu_s"] for i in infos),
                    simulated_s=sum(i["simulated_s"] for i in infos))
