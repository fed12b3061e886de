"""The state of one chute run, or of a vmapped batch of them: :class:`Sim` and :func:`new_sim`.

A :class:`Sim` bundles the integrator state (:class:`granular_jax.dem.integrate.State`:
positions (N, 2), velocities (N, 2), spins (N,), forces, contact tables), the chute, the
contact law, the protocol theta(t) and the units; a batch has a leading member axis (B, ...)
on every leaf. The recorded series (``series``: per-block observables, internal units) and
the chunking of the driver (:mod:`granular_jax.dem.driver`) ride along.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..protocol import Protocol
from .integrate import State, initial_state, initial_state_jit
from .neighbors import allocate
from .system import Chute, Law, Units

MAX_BLOCK_STEPS = 200  # default cap on block_steps: bounds the spacing of the recorded series (and of the chunks)

@dataclasses.dataclass(frozen=True)
class Sim:
    """Everything one (or a batch of) chute run needs; ``batched`` when leaves have a leading
    batch axis. Immutable: the driver (:func:`granular_jax.dem.driver.advance`) and every run
    return a new Sim, and :meth:`replace` makes a changed copy. ``series`` holds the per-block
    observables (numpy, internal units) as {name: tuple of per-chunk arrays (blocks,) or
    (blocks, batch)}."""

    state: State
    chute: Chute
    law: Law
    protocol: Protocol
    units: Units
    skin: float = 0.3
    block_steps: int = 50
    blocks_per_chunk: int = 20
    max_block_steps: int = MAX_BLOCK_STEPS
    schedule: str = "fixed"
    batched: bool = False
    chunk: int = 0
    series: dict = dataclasses.field(default_factory=dict)
    n_realloc: int = 0
    n_stale: int = 0  # chunks redone with shorter blocks
    profile_sums: object = None  # running ProfileSums of a steady measurement (checkpointed)
    stage: int = 0  # the stage of run_protocol being run (checkpointed)
    open_end: object = None  # an open chute's layout (granular_jax.dem.open_chute.OpenEnd) or None: periodic
    # a resumed run whose tables, rebuilt at the checkpoint's shapes, overflow: the checkpoint's
    # history, which the first chunk's reallocation carries (as the uninterrupted run carries its
    # own tables'); None once a chunk has run
    regrow_history: object = None

    def replace(self, **changes) -> Sim:
        """A copy with ``changes`` (fields by name)."""
        return dataclasses.replace(self, **changes)

    @property
    def steps_per_chunk(self) -> int:
        return self.block_steps * self.blocks_per_chunk

    @property
    def time_s(self) -> float:
        """Simulated time of the run [s] (first member of a batch)."""
        step = np.asarray(self.state.step).reshape(-1)[0]
        dt = np.asarray(self.law.dt).reshape(-1)[0]
        return float(step * dt * self.units.time)

    def theta_deg(self) -> float:
        p = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape(-1)[0], self.protocol)
        return float(np.rad2deg(p.theta(self.time_s)))


def new_sim(pos, vel, omega, chute: Chute, law: Law, protocol: Protocol, units: Units, *, skin=0.3,
            block_steps=50, blocks_per_chunk=20, schedule="fixed", history=None, step=0,
            max_block_steps=MAX_BLOCK_STEPS, min_capacity=None, exact_capacity=False, fit_capacity=False,
            force=None, torque=None, n_sliding=None) -> Sim:
    """Allocate the tables and evaluate forces. history: an old Contacts to carry springs
    from (pair-matched). force/torque/n_sliding: restore exactly (checkpoints).

    A batch (``pos`` (B, N, 2)) is spread over the devices (``jax.devices()``) by member when
    there are several and their count divides B, each device running its members' chunks (no
    communication). On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (with
    ``--xla_cpu_multi_thread_eigen=false``) gives one device per core: a batch of 8 x 400
    grains then runs 1.2-1.7x faster than on one core (``benchmarks/bench_dem.py --devices
    2``, the same members bit for bit), where XLA's own threads are slower than one."""
    batched = pos.ndim == 3
    if batched:
        pos, vel, omega, chute, law, protocol, history = over_devices(
            (pos, vel, omega, chute, law, protocol, history), pos.shape[0])
    # resumed at the checkpoint's shapes, an overflowing table is not an error: the uninterrupted
    # run's next chunk overflows there too, and the driver grows the tables as it did
    contacts, _ = allocate(pos, chute, skin, old=history, min_capacity=min_capacity, exact=exact_capacity,
                           fit=fit_capacity, check=not exact_capacity)
    overflowed = exact_capacity and bool(jnp.any(contacts.overflow))
    tu = units.time
    stp = jnp.asarray(step, jnp.int32)
    if batched:
        st = _initial_batch(pos, vel, omega, contacts, chute, law, protocol, stp, tu)
    else:
        st = initial_state_jit(pos, vel, omega, contacts, chute, law, protocol, tu, stp)
    if force is not None:
        st = eqx.tree_at(lambda s: (s.force, s.torque, s.n_sliding), st,
                         (jnp.asarray(force, pos.dtype), jnp.asarray(torque, pos.dtype),
                          jnp.asarray(n_sliding, jnp.int32)))
    return Sim(st, chute, law, protocol, units, skin=skin, block_steps=block_steps, blocks_per_chunk=blocks_per_chunk,
               max_block_steps=max(block_steps, max_block_steps), schedule=schedule, batched=batched,
               regrow_history=history if overflowed else None)


def over_devices(tree, batch: int):
    """``tree`` (leaves with a leading member axis of length ``batch``) placed member-wise over
    ``jax.devices()`` when there are several and their count divides ``batch``; else as it is."""
    n = jax.device_count()
    if n < 2 or batch % n:
        return tree
    return jax.device_put(tree, NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b")))


@functools.partial(jax.jit, static_argnames=("tu",))
def _initial_batch(pos, vel, omega, contacts, chute, law, protocol, step, tu):
    return jax.vmap(lambda p, v, w, c, ch, l, pr: initial_state(p, v, w, c, ch, l, pr, tu, step))(
        pos, vel, omega, contacts, chute, law, protocol)

def steps_for(sim: Sim, duration_s: float) -> int:
    """Time steps in ``duration_s`` of simulated time (first member's dt)."""
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    return int(math.ceil(float(duration_s) / dt_s - 1e-9))


def first_step(sim: Sim) -> int:
    """The step counter of the first member."""
    return int(np.asarray(sim.state.step).reshape(-1)[0])
