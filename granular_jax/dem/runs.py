"""The driver and the stages of a run: steady, start and stop runs, single or as a vmapped batch.

The driver advances a :class:`Sim` chunk by chunk (a chunk = ``blocks_per_chunk`` blocks of
``block_steps`` steps, one jitted call). After each chunk it checks, outside jit:
- overflow of any neighbour table -> reallocate with 1.25x capacity from the state at the
  chunk start, carrying history by pair, and redo the chunk;
- stale tables (motion since the rebuild beyond what the skin covers, see
  :func:`granular_jax.dem.integrate.motion_ratio`) -> halve block_steps, redo; after a good
  chunk the next one's blocks are sized for a motion ratio of ``BLOCK_TARGET``
  (:func:`next_block_steps`: the motion grows about linearly with the steps; at most twice
  as long, up to ``max_block_steps``), so a flow that slows down rebuilds less often again;
- NaN/inf or grains leaving the domain -> :class:`BlowUpError` naming the likely cause; the
  state of the last good chunk is kept (``sim`` is not advanced) for the checkpoint.

On top of it, one function per kind of run: :func:`ramp` (start / stop, detection by
:func:`granular_jax.protocol.first_detection`), :func:`steady_measure` (the one steady
measurement, windowed by simulated time), :func:`batch_sims` (the one batch builder:
packings -> a vmapped batch) and :func:`run_protocol` (the stage driver of ``dem run``:
preflow, ramp or steady run, resume from a checkpoint, the result).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..protocol import DETECT_WINDOW_S, Protocol, first_detection, past_limit
from .integrate import State, initial_state, initial_state_jit, run_blocks_batch, run_blocks_jit
from .measure import (
    MOMENTUM_TOL,
    PHI_MIN,
    STEADY_TOL,
    U_FLOW,
    accel_over_g_cos,
    add_sums,
    bulk,
    ensemble_sums,
    mean_velocity,
    observe,
    profile_sums_batch_jit,
    profile_sums_jit,
    profiles,
    steady_stats,
)
from .neighbors import History, allocate, capacities, grown_capacities
from .system import Chute, Law, Units


BLOCK_TARGET = 0.75  # the motion ratio the next chunk's blocks are sized for (1: stale)
MAX_BLOCK_STEPS = 200  # default cap on block_steps: bounds the spacing of the recorded series (and of the chunks)


def next_block_steps(steps: int, motion: float, cap: int) -> int:
    """Block length for the next chunk after a good one of ``steps``-step blocks whose largest
    motion ratio was ``motion``: ``steps * BLOCK_TARGET / motion`` (the motion grows about
    linearly with the steps), changed only when that is 1.25x longer (at most 2x, up to
    ``cap``) or 1.2x shorter (motion > 0.9: at most halved), so block lengths stay put in a
    steady flow."""
    want = steps * BLOCK_TARGET / motion if motion > 0 else math.inf
    if want >= 1.25 * steps and steps < cap:
        return int(min(cap, 2 * steps, want))
    if motion > 0.9:
        return max(1, int(max(steps // 2, want)))
    return steps


class BlowUpError(RuntimeError):
    """The simulation produced NaN/inf or lost grains; the message names the likely cause."""


class NotSteadyError(RuntimeError):
    """A flow that must be steady (the preparation of a ramp) did not pass the steadiness
    test within its time limit; the message names the limit and the last drift."""


@dataclasses.dataclass
class Sim:
    """Everything one (or a batch of) chute run needs; ``batched`` when leaves have a leading
    batch axis. ``series`` collects the per-block observables (numpy, internal units)."""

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
    contacts, _ = allocate(pos, chute, skin, old=history, min_capacity=min_capacity, exact=exact_capacity,
                           fit=fit_capacity)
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
               max_block_steps=max(block_steps, max_block_steps), schedule=schedule, batched=batched)


def over_devices(tree, batch: int):
    """``tree`` (leaves with a leading member axis of length ``batch``) placed member-wise over
    ``jax.devices()`` when there are several and their count divides ``batch``; else as it is."""
    n = jax.device_count()
    if n < 2 or batch % n:
        return tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    return jax.device_put(tree, NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b")))


@functools.partial(jax.jit, static_argnames=("tu",))
def _initial_batch(pos, vel, omega, contacts, chute, law, protocol, step, tu):
    return jax.vmap(lambda p, v, w, c, ch, l, pr: initial_state(p, v, w, c, ch, l, pr, tu, step))(
        pos, vel, omega, contacts, chute, law, protocol)


def _blowup_message(sim: Sim, flags) -> str:
    t = sim.time_s
    dt_ratio = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    if np.any(flags["nonfinite"]):
        return (f"DEM blew up at t = {t:.4g} s (NaN/inf in positions or velocities): the time step "
                f"({dt_ratio:.3g} s) is probably too large for the contact stiffness, or grains were "
                f"placed overlapping; the last good state is kept")
    return (f"DEM blew up at t = {t:.4g} s: grains left the domain (below z = 0 or above "
            f"lz - 3 = {sim.chute.lz - 3:g} d): a hole in the base or a violent collision (time step too "
            f"large for the stiffness?); the last good state is kept")


def _step0(sim: Sim) -> int:
    return int(np.asarray(sim.state.step).reshape(-1)[0])


def steps_for(sim: Sim, duration_s: float) -> int:
    """Time steps in ``duration_s`` of simulated time (first member's dt)."""
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    return int(math.ceil(float(duration_s) / dt_s - 1e-9))


def advance(sim: Sim, n_chunks: int | None = None, *, duration_s: float | None = None,
            on_chunk: Callable | None = None, stop_when: Callable | None = None) -> Sim:
    """Run ``n_chunks`` chunks, or (``duration_s``) chunks until the simulated time has grown
    by at least duration_s: a chunk redone with shorter blocks is shorter, so a stage given
    as a time is run by time, never by a chunk count. In place. ``on_chunk(sim,
    series_chunk)`` after each good chunk (checkpoints, progress); ``stop_when(sim) -> bool``
    ends the loop early."""
    if (n_chunks is None) == (duration_s is None):
        raise TypeError("advance: give exactly one of n_chunks and duration_s")
    tu = sim.units.time
    target = None if duration_s is None else _step0(sim) + steps_for(sim, duration_s)
    done_chunks = 0
    while (target is None and done_chunks < int(n_chunks)) or (target is not None and _step0(sim) < target):
        done_chunks += 1
        while True:
            kw = dict(observe=observe if sim.open_end is None else sim.open_end.observer(),
                      n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps,
                      skin=sim.skin, schedule=sim.schedule)
            fn = run_blocks_batch if sim.batched else run_blocks_jit
            new, ser, flags = fn(sim.state, sim.chute, sim.law, sim.protocol, tu, **kw)
            flags = jax.device_get(flags)
            if np.any(flags["overflow"]):  # checked first: an overflowed chunk is not physics
                grow = grown_capacities(new.contacts)
                if grow == capacities(sim.state.contacts):  # flagged but no bit set: grow all
                    k, p, c, w = grow
                    grow = (int(math.ceil(1.25 * k)) + 1, int(math.ceil(1.25 * p)) + 2, int(math.ceil(1.25 * c)) + 1,
                            w + 1)
                contacts, _ = allocate(sim.state.pos, sim.chute, sim.skin, old=sim.state.contacts,
                                       min_capacity=grow)
                sim.state = eqx.tree_at(lambda s: s.contacts, sim.state, contacts)
                sim.n_realloc += 1
                continue
            if np.any(flags["stale"]):
                if sim.block_steps <= 1:
                    raise BlowUpError("grains move more than skin/2 in one step: blow-up or skin too small")
                sim.block_steps = max(1, sim.block_steps // 2)
                sim.n_stale += 1
                continue
            if np.any(flags["nonfinite"]) or np.any(flags["escaped"]):
                raise BlowUpError(_blowup_message(sim, flags))
            break
        sim.state = new
        sim.chunk += 1
        if sim.open_end is not None:  # the grains past the open end leave the dynamics
            sim.open_end.remove_outflow(sim)
        sim.block_steps = next_block_steps(sim.block_steps, float(np.max(flags["motion"])), sim.max_block_steps)
        ser = jax.device_get(ser)
        for key, val in ser.items():
            val = np.asarray(val)
            if sim.batched:
                val = np.swapaxes(val, 0, 1)  # (blocks, batch)
            sim.series.setdefault(key, []).append(val)
        if on_chunk is not None:
            on_chunk(sim, ser)
        if stop_when is not None and stop_when(sim):
            break
    return sim


def restart(sim: Sim, protocol: Protocol) -> Sim:
    """Begin a new stage (in place): ``protocol``, t = 0 (the step counter), empty series."""
    sim.protocol = protocol
    sim.state = eqx.tree_at(lambda s: s.step, sim.state, jnp.zeros_like(sim.state.step))
    sim.series, sim.chunk = {}, 0
    return sim


def _tail_chunks(sim: Sim, last_s: float) -> int:
    """Index of the first recorded chunk such that the chunks from it on span more than
    ``last_s`` of simulated time (0 if the whole series does not)."""
    steps = sim.series["step"]
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    end = np.asarray(steps[-1])[-1].reshape(-1)[0]
    k = len(steps) - 1
    while k > 0 and (end - np.asarray(steps[k])[0].reshape(-1)[0]) * dt_s <= last_s:
        k -= 1
    return k


def series_si(sim: Sim, last_s: float | None = None) -> dict:
    """The recorded series in SI, named as :data:`granular_jax.tables.TIMESERIES`: t_s [s],
    theta_deg [deg], u_top_m_s [m/s], ke_j [J], n_sliding, z_max_m [m] ((blocks,) arrays, or
    (blocks, batch) for a batch). ``last_s``: only the trailing chunks that cover more than
    the last ``last_s`` seconds (every sample with t >= t_end - last_s; the tests run after
    every chunk read only this, so a long stage costs time linear in its length)."""
    if not sim.series:
        return {}
    k = 0 if last_s is None else _tail_chunks(sim, float(last_s))
    s = {key: np.concatenate(v[k:], axis=0) for key, v in sim.series.items()}
    u = sim.units
    dt = np.asarray(sim.law.dt)
    t = s["step"] * (dt if not sim.batched else dt[None, :]) * u.time
    if "theta" in s:  # recorded by a driver that changes the protocol within a stage (the held erosion ramp)
        theta = np.rad2deg(s["theta"])
    else:
        p = jax.tree_util.tree_map(np.asarray, sim.protocol)
        theta = np.rad2deg(p.theta0 + p.theta_dot * t)  # Protocol.theta in numpy (no float32 rounding)
    return dict(t_s=t, theta_deg=theta, u_top_m_s=s["u_top"] * u.velocity, ke_j=s["ke"] * u.mass * u.velocity**2,
                n_sliding=s["n_sliding"], z_max_m=s["z_max"] * u.length)


def chunks_for(sim: Sim, duration_s: float) -> int:
    """Chunks of the current length in ``duration_s`` (an estimate, for progress bars)."""
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    return max(1, int(math.ceil(duration_s / (dt_s * sim.steps_per_chunk))))


def _detection(sim: Sim, window_s: float):
    """(first detected block per member or -1, windowed u_top, series) of the recorded
    ramp (:func:`granular_jax.protocol.first_detection` on the first member's times)."""
    s = series_si(sim)
    t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    first, u = first_detection(sim.protocol, t, s["u_top_m_s"], window_s)
    return first, u, s


class _RampDone:
    """``stop_when`` of a ramp: every member has detected (windowed u_top crossed its
    threshold in some chunk), or the ramp went past the angle at which it gives up. After
    each chunk only the newest chunk's samples are tested, each with its full trailing
    window (:func:`series_si` with ``last_s``), so the test costs the same at every chunk."""

    def __init__(self, window_s: float):
        self.window_s, self.seen = float(window_s), None

    def __call__(self, sim: Sim) -> bool:
        steps = np.asarray(sim.series["step"][-1])
        new = len(steps)  # samples of the newest chunk
        dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
        span = (steps[-1].reshape(-1)[0] - steps[0].reshape(-1)[0]) * dt_s + self.window_s
        s = series_si(sim, last_s=span)
        t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
        first, _ = first_detection(sim.protocol, t, s["u_top_m_s"], self.window_s, start=len(t) - new)
        hit = first >= 0  # in the newest chunk (the older ones were tested when they were new)
        self.seen = hit if self.seen is None else (self.seen | hit)
        return bool(np.all(self.seen)) or bool(past_limit(sim.theta_deg()))


def ramp(sim: Sim, *, window_s=DETECT_WINDOW_S, max_duration_s=60.0, on_chunk=None) -> dict:
    """Start or stop run with ``sim.protocol``: advance until every member detects (windowed
    u_top crosses u_t / u_stop), theta passes +-THETA_LIMIT_DEG, or max_duration_s. Returns
    theta at detection [deg] (NaN where not detected), detected, the windowed u_top."""
    advance(sim, duration_s=max_duration_s, on_chunk=on_chunk, stop_when=_RampDone(window_s))
    first, u_win, s = _detection(sim, window_s)
    th = s["theta_deg"] if s["theta_deg"].ndim == 2 else s["theta_deg"][:, None]
    theta_det = np.where(first >= 0, th[np.maximum(first, 0), np.arange(th.shape[1])], np.nan)
    return dict(theta_detect_deg=theta_det, detected=first >= 0, u_top_window=u_win)


def steady_measure(sim: Sim, duration_s: float, *, transient_fraction=0.5, window_start_s: float | None = None,
                   steady_tol=STEADY_TOL, u_flow=U_FLOW, dz=1.0, sums=None, on_chunk=None) -> dict:
    """The steady measurement: advance ``duration_s`` of simulated time at ``sim.protocol``;
    the last (1 - transient_fraction) of it is the measurement window, by time.

    u_top statistics over the window's blocks (:func:`granular_jax.dem.measure.steady_stats`:
    u_top_m_s, u_top_std_m_s, u_late_m_s, drift, flowing, steady; per member for a batch),
    ``window_s`` = (start, end) [s]. Profiles are coarse-grained over x and over snapshots
    taken after every chunk that ends in the window: ``profiles`` (for a batch the ensemble
    average over members, same L_x) and, for a batch, ``member_profiles`` (one per member),
    on bins of ``dz`` from z = 0 up to the escape bound lz - 3 (fixed by the chute, so a
    resumed measurement has the same bins), empty bins above the layer trimmed; ``sums``
    the summed snapshots. ``window_start_s`` (simulated time of the window start,
    overriding transient_fraction) and ``sums`` (profile sums so far, kept in
    ``sim.profile_sums`` after every chunk for checkpoints) continue an interrupted
    measurement exactly (the window and the profiles then cover the whole run, not only
    what follows the resume)."""
    t_start = sim.time_s
    t_window = t_start + transient_fraction * float(duration_s) if window_start_s is None else float(window_start_s)
    edges = profile_edges(sim, dz)
    acc = {"sums": sums}
    n_before = 0 if window_start_s is not None else sum(len(v) for v in sim.series.get("u_top", []))
    sim.profile_sums = sums

    def cb(s, ser):
        if s.time_s > t_window * (1 + 1e-12):
            f = profile_sums_batch_jit if s.batched else profile_sums_jit
            acc["sums"] = add_sums(acc["sums"], f(s.state, s.chute, s.law, edges))
            s.profile_sums = acc["sums"]
        if on_chunk is not None:
            on_chunk(s, ser)

    if duration_s > 0:
        advance(sim, duration_s=duration_s, on_chunk=cb)
    sim.profile_sums = None
    s = series_si(sim)
    t_rec = s["t_s"][n_before:] if s["t_s"].ndim == 1 else s["t_s"][n_before:, 0]
    i0 = n_before + int(np.searchsorted(t_rec, t_window * (1 + 1e-12), side="left"))
    res = steady_stats(s["u_top_m_s"][i0:], steady_tol, u_flow)
    res["window_s"] = (s["t_s"][i0], s["t_s"][-1])
    if acc["sums"] is not None:
        res["sums"] = sums = jax.device_get(acc["sums"])
        res.update(window_profiles(sim, sums, edges))
    return res


def profile_edges(sim: Sim, dz: float = 1.0):
    """The bin edges of the measured profiles: ``dz`` from z = 0 up to the escape bound lz - 3
    (fixed by the chute, so resumed and repeated measurements share their bins)."""
    nbin = int(math.ceil((sim.chute.lz - 3.0) / dz))
    return jnp.asarray(np.arange(nbin + 1) * dz, sim.state.pos.dtype)


def window_profiles(sim: Sim, sums, edges) -> dict:
    """``profiles`` (the ensemble over members for a batch) and, for a batch,
    ``member_profiles`` from summed snapshots (:func:`granular_jax.dem.measure.profiles` at
    the sim's current angle), the empty bins above the layer trimmed."""
    theta = np.deg2rad(sim.theta_deg())
    nbin = int(np.asarray(edges).shape[0]) - 1
    ens = ensemble_sums(sums) if sim.batched else sums
    mass = np.asarray(ens.mass)
    occupied = np.nonzero(mass > 1e-9 * mass.max())[0]
    keep = min(nbin, (occupied[-1] + 2) if occupied.size else 1)

    def profile(x):
        return {k: v[:keep] for k, v in profiles(x, np.asarray(edges), sim.chute.lx, theta).items()}

    out = dict(profiles=profile(ens))
    if sim.batched:
        out["member_profiles"] = [profile(jax.tree_util.tree_map(lambda a, i=i: a[i], sums))
                                  for i in range(np.asarray(sums.n).shape[0])]
    return out


def trailing_steady(sim: Sim, window_s: float, steady_tol=STEADY_TOL, u_flow=U_FLOW) -> dict:
    """The steadiness test on the trailing ``window_s`` of the recorded series: the
    statistics of :func:`granular_jax.dem.measure.steady_stats` over the blocks recorded in
    the last window_s (per member for a batch: flowing, drift between its halves <
    steady_tol), and ``drift_prev``, the relative difference of its mean u_top from the
    mean over the window before it, also < steady_tol for ``steady``; ``all_steady``
    (every member steady and the stage at least 2 window_s long) and ``window_s`` = (start,
    end) [s]."""
    s = series_si(sim, last_s=2 * float(window_s))
    t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    if t.size == 0:
        return dict(all_steady=False, drift=np.nan, u_top_m_s=np.nan, window_s=(0.0, 0.0))
    i0 = int(np.searchsorted(t, t[-1] - float(window_s), side="left"))
    ip = int(np.searchsorted(t, t[-1] - 2 * float(window_s), side="left"))
    u = s["u_top_m_s"]
    res = steady_stats(u[i0:], steady_tol, u_flow)
    # and the window before: a slow rise under fluctuations can pass one window's half test
    # by chance (measured: a thin layer passed at 0.16 m/s on its way to 0.25 m/s)
    prev = np.mean(u[ip:i0], axis=0) if i0 > ip else np.full_like(np.asarray(res["u_top_m_s"]), np.nan)
    res["drift_prev"] = np.abs(res["u_top_m_s"] - prev) / np.maximum(np.abs(res["u_top_m_s"]), 1e-12)
    res["steady"] = res["steady"] & (res["drift_prev"] < steady_tol)
    long_enough = t[-1] >= 2 * float(window_s) * (1 - 1e-9)
    res["all_steady"] = bool(long_enough and np.all(res["steady"]))
    res["window_s"] = (float(t[i0]), float(t[-1]))
    return res


def flow_until_steady(sim: Sim, max_s: float, *, window_s: float, steady_tol=STEADY_TOL, u_flow=U_FLOW,
                      min_s: float = 0.0, on_chunk=None, what: str = "the flow") -> dict:
    """Advance ``sim`` (at its protocol, from its current time) until the steadiness test of
    :func:`trailing_steady` passes (the test of a steady run: flowing, and the means of
    u_top over the two halves of the trailing ``window_s`` differ by less than steady_tol;
    and the same for the means of the last two windows) and at least ``min_s`` has run; at
    most until ``max_s`` of stage time.
    Raises :class:`NotSteadyError` naming the limit and the last drift if it is not steady
    by then (a ramp must never start from an unsteady flow). Returns the trailing-window
    statistics plus ``u_top_m_s`` (its mean u_top, per member for a batch) and
    ``flowed_s`` (the stage time flowed)."""
    def check(s):
        return s.time_s >= min_s * (1 - 1e-9) and trailing_steady(s, window_s, steady_tol, u_flow)["all_steady"]

    if not (sim.series and check(sim)):
        remaining = float(max_s) - sim.time_s
        if remaining > 0:
            advance(sim, duration_s=remaining, on_chunk=on_chunk, stop_when=check)
    res = trailing_steady(sim, window_s, steady_tol, u_flow)
    if not (res["all_steady"] and sim.time_s >= min_s * (1 - 1e-9)):
        drift = np.atleast_1d(res["drift"])
        u = np.atleast_1d(res["u_top_m_s"])
        raise NotSteadyError(
            f"{what} at {sim.theta_deg():g} deg was not steady within its limit of {float(max_s):g} s: the drift "
            f"of u_top between the halves of the last {float(window_s):g} s is "
            f"{', '.join(f'{x:+.3g}' for x in drift)} (tolerance {steady_tol:g}), u_top "
            f"{', '.join(f'{x:.3g}' for x in u)} m/s (flowing above {u_flow:g}); raise the limit "
            f"(dem run --preflow, dem prepare --flow-s) or check that the layer flows at this angle")
    res["flowed_s"] = sim.time_s
    return res


def flow_until_balanced(sim: Sim, max_s: float, *, window_s: float, measure_s: float = 0.0,
                        momentum_tol=MOMENTUM_TOL, steady_tol=STEADY_TOL, u_flow=U_FLOW, dz=1.0, margin=2.0,
                        phi_min=PHI_MIN, min_s: float = 0.0, on_chunk=None, carry: dict | None = None) -> dict:
    """Advance ``sim`` (at its protocol, from its current time) until every member is steady
    by the drift test of :func:`trailing_steady` over the trailing ``window_s`` *and* by the
    layer's momentum balance over the same window, |dU/dt| / (g cos theta) < momentum_tol,
    U(t) the mass-weighted mean downslope velocity of the snapshots taken after every chunk
    (least-squares slope), i.e. |tan theta - mu_base| with mu_base the base's shear/normal
    force ratio; at least ``min_s``, at most ``max_s`` of stage time. Then, if it passed and
    ``measure_s`` > 0, it flows on for ``measure_s`` and measures over that (else over the
    trailing window_s). It does not raise: a run not steady by ``max_s`` is returned flagged
    (a flow curve keeps it).

    ``carry``: a dict that holds the run's state besides ``sim`` (the profile snapshots of the
    trailing window; once the test has passed, the stage time it passed at): keep it with a
    checkpoint of ``sim`` taken in ``on_chunk`` and pass both back to resume the run there; the
    resumed run ends as the uninterrupted one (the same chunks from the same state).

    Why not the bulk |<mu> - tan theta| < momentum_tol as the test: at h = 10 d, L_x = 40 d
    (``benchmarks/dem_mu_noise.py``, docs/dem_calibration/mu_noise_h10.txt) the bulk mean mu of
    one member fluctuates by 0.024 over 0.5 s windows and 0.010 over 2 s, so that test would
    pass or fail by chance; dU/dt / (g cos theta) fluctuates by 0.0015 and 0.00013. The bulk
    mu is reported with its standard error.

    Returns the window's u_top statistics (:func:`trailing_steady`), ``profiles`` /
    ``member_profiles`` (:func:`window_profiles`), per member for a batch: ``mu_minus_tan``
    (bulk, :func:`granular_jax.dem.measure.bulk`, ``margin`` [d], ``phi_min``) and
    ``mu_minus_tan_se`` (from four sub-windows), ``accel_over_g_cos`` (dU/dt / (g cos theta)
    over the window), ``steady_balance`` (steady by both tests); ``window_s`` = (start, end),
    ``flowed_s``, ``passed_s`` (stage time at which the test passed, NaN if it did not)."""
    edges = profile_edges(sim, dz)
    f = profile_sums_batch_jit if sim.batched else profile_sums_jit
    carry = {} if carry is None else carry
    snaps = carry.setdefault("snaps", [])  # (chunk end time [s], profile sums of the state there)
    theta = np.deg2rad(sim.theta_deg())
    tan, tu = float(np.tan(theta)), sim.units.time
    keep_s = max(float(window_s), float(measure_s))

    def stats(s, w, with_profiles=True):
        tr = trailing_steady(s, w, steady_tol, u_flow)
        ws = tr["window_s"][1] - float(w)
        inside = [(t, x) for t, x in snaps if t > ws * (1 + 1e-12)]
        nan = np.full(np.shape(tr["u_top_m_s"]), np.nan)
        if len(inside) < 2:
            return tr, None, dict(mu_minus_tan=nan, mu_minus_tan_se=nan, accel_over_g_cos=nan)
        accel = accel_over_g_cos([t / tu for t, _ in inside], [mean_velocity(x) for _, x in inside], theta)
        if not with_profiles:
            return tr, None, dict(accel_over_g_cos=accel)
        one = (lambda v: v) if s.batched else (lambda v: v[0])  # noqa: E731

        def mu_tan(xs):
            pr = window_profiles(s, functools.reduce(add_sums, xs), edges)
            return pr, np.array([bulk(p, margin, phi_min)["mu"] - tan
                                 for p in (pr["member_profiles"] if s.batched else [pr["profiles"]])])

        xs = [x for _, x in inside]
        pr, mmt = mu_tan(xs)
        parts = np.array_split(np.arange(len(xs)), 4)
        sub = np.array([mu_tan([xs[i] for i in g])[1] for g in parts if len(g)])
        se = sub.std(axis=0, ddof=1) / np.sqrt(len(sub)) if len(sub) > 1 else np.full(mmt.shape, np.nan)
        return tr, pr, dict(mu_minus_tan=one(mmt), mu_minus_tan_se=one(se), accel_over_g_cos=accel)

    def cb(s, ser):
        snaps.append((s.time_s, jax.device_get(f(s.state, s.chute, s.law, edges))))
        while len(snaps) > 1 and snaps[1][0] <= s.time_s - keep_s:
            snaps.pop(0)  # older than any window (one kept: the edge chunk)
        if on_chunk is not None:
            on_chunk(s, ser)

    def check(s):
        if s.time_s < min_s * (1 - 1e-9):
            return False
        tr, _, m = stats(s, window_s, with_profiles=False)
        return bool(tr["all_steady"] and np.all(np.abs(m["accel_over_g_cos"]) < momentum_tol))

    if "passed_s" not in carry:  # else resumed in the measurement
        remaining = float(max_s) - sim.time_s
        if remaining > 0 and not (snaps and check(sim)):  # (resumed at the chunk that passed: no more)
            advance(sim, duration_s=remaining, on_chunk=cb, stop_when=check)
        passed = bool(snaps) and check(sim)
        carry["passed_s"] = sim.time_s if passed else float("nan")
        carry["measure_end_step"] = _step0(sim) + steps_for(sim, measure_s)
    passed_s = carry["passed_s"]
    passed = not np.isnan(passed_s)
    w = float(window_s)
    if passed and measure_s > 0:
        left = carry["measure_end_step"] - _step0(sim)
        if left > 0:
            dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
            advance(sim, duration_s=(left - 0.5) * dt_s, on_chunk=cb)  # (ceil: exactly `left` steps)
        w = float(measure_s)
    res, pr, m = stats(sim, w)
    if pr is not None:
        res.update(pr)
    res.update(m)
    long_enough = res["window_s"][1] >= 2 * w * (1 - 1e-9)
    res["steady_balance"] = (np.asarray(res["steady"]) & (np.abs(m["accel_over_g_cos"]) < momentum_tol)
                             & long_enough & passed)
    res["window_s"] = (res["window_s"][1] - w, res["window_s"][1])
    res["flowed_s"], res["passed_s"] = sim.time_s, passed_s
    return res


class Progress:
    """A progress bar (tqdm, stderr) in simulated seconds, with theta and u_top of the first
    member: call it as ``on_chunk(sim, series_chunk)``. ``total_s``: the stages' time limits
    added up (None: open-ended); each stage restarts its time at 0 (:func:`restart`), the
    bar adds the stages up (a stage that ends early, by detection or steadiness, leaves the
    bar short of its total)."""

    def __init__(self, desc: str | None = None, total_s: float | None = None, *, disable: bool = False,
                 postfix: bool = True):
        import sys

        from tqdm import tqdm

        # miniters fixed (tqdm's dynamic miniters would, after the jump of a resumed stage, wait for as
        # many simulated seconds again before the next refresh): a refresh every mininterval of wall time
        # to a terminal every second; to a log file (a background campaign) every minute, so logs stay small
        every_s = 1.0 if sys.stderr.isatty() else 60.0
        self.bar = tqdm(total=total_s, desc=desc, unit="s", disable=disable, file=sys.stderr, mininterval=every_s,
                        miniters=1e-12,
                        bar_format="{l_bar}{bar}| {n:.3f}/{total_fmt} s simulated [{elapsed}<{remaining}{postfix}]")
        self.offset, self.last, self.postfix = 0.0, 0.0, postfix and not disable

    def __call__(self, sim: Sim, ser=None) -> None:
        t = sim.time_s
        if t < self.last - 1e-12:  # a new stage began
            self.offset += self.last
        self.last = t
        self.bar.update(self.offset + t - self.bar.n)
        if self.postfix and sim.series:
            u = float(np.asarray(sim.series["u_top"][-1])[-1].reshape(-1)[0]) * sim.units.velocity
            self.bar.set_postfix(theta=f"{sim.theta_deg():.2f}", u_top=f"{u:.4f}", refresh=False)

    def close(self) -> None:
        self.bar.close()


# ------------------------------------------------------------------ batches


def stack_members(items):
    """Stack a list of pytrees along a new leading axis (packings -> a vmapped batch)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *items)


def _history(sim: Sim, k: int, p: int) -> History:
    """A single sim's contact history padded to k grain slots and p base slots."""
    n, c = sim.chute.n, sim.state.contacts

    def pad(a, width, fill):
        a = jnp.asarray(a)
        extra = width - a.shape[-1]
        return a if extra == 0 else jnp.concatenate([a, jnp.full(a.shape[:-1] + (extra,), fill, a.dtype)], axis=-1)

    return History(pad(c.nbrs.idx, k, n), pad(c.shear, k, 0), pad(c.bi, p, n), pad(c.bk, p, n), pad(c.bshear, p, 0))


def batch_sims(sims, protocols=None) -> Sim:
    """Several single-system Sims with the same grain count, base and L_x (packings of one
    thickness and different seeds: the count depends on h and L_x only) as one vmapped
    batch, starting at step 0.

    The box height becomes the largest member's (a static field), the tables are
    reallocated for the batch at the widest member's capacities, each member's contact
    history is carried over by pair, and the batch runs with the shortest member's blocks.
    ``protocols``: one per member, or one Protocol for all (default: each member's own).
    Its members are spread over the devices as :func:`new_sim` says.
    """
    sims = list(sims)
    key = {(s.chute.n, s.chute.n_base, s.chute.lx) for s in sims}
    if len(key) != 1 or any(s.batched for s in sims):
        raise ValueError("batch_sims: members must be single systems with the same grain count, base and L_x, "
                         f"got (n, n_base, lx) = {sorted(key)}")
    if protocols is None:
        protocols = [s.protocol for s in sims]
    elif isinstance(protocols, Protocol):
        protocols = [protocols] * len(sims)
    if len(protocols) != len(sims):
        raise ValueError(f"batch_sims: need one protocol per member ({len(sims)}), got {len(protocols)}")
    lz = max(s.chute.lz for s in sims)
    caps = [capacities(s.state.contacts) for s in sims]
    k, p = max(c[0] for c in caps), max(c[1] for c in caps)
    st = [s.state for s in sims]
    arrays = (stack_members([x.pos for x in st]), stack_members([x.vel for x in st]),
              stack_members([x.omega for x in st]), stack_members([dataclasses.replace(s.chute, lz=lz) for s in sims]),
              stack_members([s.law for s in sims]), stack_members(protocols),
              stack_members([_history(s, k, p) for s in sims]))
    pos, vel, omega, chute, law, prot, hist = arrays
    s0 = sims[0]
    if any(s.open_end != s0.open_end for s in sims):
        raise ValueError("batch_sims: members must share the open chute's layout (or all be periodic)")
    out = new_sim(pos, vel, omega, chute, law, prot, s0.units, skin=s0.skin,
                  block_steps=min(s.block_steps for s in sims), blocks_per_chunk=s0.blocks_per_chunk,
                  schedule=s0.schedule, history=hist, max_block_steps=s0.max_block_steps,
                  min_capacity=(k, p, max(c[2] for c in caps), max(c[3] for c in caps)))
    out.open_end = s0.open_end
    return out


def member(sim: Sim, i: int) -> Sim:
    """Member ``i`` of a batched sim as a single sim (same tables, history kept; new series)."""
    take = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731
    return dataclasses.replace(sim, state=take(sim.state), chute=take(sim.chute), law=take(sim.law),
                               protocol=take(sim.protocol), batched=False, series={}, profile_sums=None, chunk=0,
                               n_realloc=0)


def _mean_std(x):
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    m = float(np.mean(x[ok])) if ok.any() else float("nan")
    sd = float(np.std(x[ok], ddof=1)) if ok.sum() > 1 else float("nan")
    return m, sd


def ensemble_steady(sims, theta_deg: float, duration_s: float, *, transient_fraction=0.5, on_chunk=None) -> dict:
    """Steady runs of several packings at one angle as one vmapped batch
    (:func:`batch_sims`, :func:`steady_measure`): per-member statistics over the window (the
    last 1 - transient_fraction of the run), the mean and sample standard deviation of
    u_top over members (``mean_m_s``, ``std_m_s``) [m/s], the ensemble profiles, ``sim``."""
    batch = sims if isinstance(sims, Sim) else batch_sims(sims)
    if not batch.batched:
        raise ValueError("ensemble_steady: needs a batch (a list of Sims or a batched Sim)")
    batch.protocol = stack_members([Protocol.constant(theta_deg)] * np.asarray(batch.state.step).shape[0])
    r = steady_measure(batch, duration_s, transient_fraction=transient_fraction, on_chunk=on_chunk)
    m, sd = _mean_std(r["u_top_m_s"])
    return dict(r, mean_m_s=m, std_m_s=sd, sim=batch)


# ------------------------------------------------------------------ the stage driver


def _run_stages(protocol: Protocol, preflow_s: float = 0.0) -> list[str]:
    """The stages of a run: ``steady`` for a constant angle; ``ramp`` for a start or stop
    ramp, which a stop ramp with preflow_s > 0 precedes by ``preflow`` (steady flow at its
    start angle for preflow_s)."""
    kind = protocol.columns()["protocol"]
    if kind == "steady":
        return ["steady"]
    return (["preflow"] if kind == "stop" and preflow_s > 0 else []) + ["ramp"]


def run_protocol(sim: Sim, protocol: Protocol, duration_s: float, *, preflow_s: float = 0.0,
                 steady_window_s: float = 0.0, preflow_min_s: float = 0.0, window_s: float = DETECT_WINDOW_S,
                 steady_tol=STEADY_TOL, u_flow=U_FLOW, resume: dict | None = None,
                 on_chunk: Callable | None = None) -> dict:
    """Run one DEM protocol from a packing, stage by stage (:func:`_run_stages`); each stage
    starts at t = 0 and runs by simulated time.

    - ``preflow`` (stop ramps): flow at the ramp's start angle until it is steady
      (:func:`flow_until_steady`: the steadiness test of steady runs on the trailing
      ``steady_window_s``, and at least ``preflow_min_s``), at most ``preflow_s``: past that
      it raises :class:`NotSteadyError` (never a ramp from an unsteady flow).
      ``steady_window_s = 0``: no test, flow for exactly ``preflow_s`` (the old stage);
    - ``ramp`` (start / stop): at most ``duration_s``, until detected
      (:func:`granular_jax.protocol.first_detection` over ``window_s``) or past
      :data:`granular_jax.protocol.THETA_LIMIT_DEG`;
    - ``steady`` (a constant angle): ``duration_s``, the window its second half
      (:func:`steady_measure`).

    ``on_chunk(sim, series_chunk)`` after every good chunk (progress, snapshots, checkpoints:
    :func:`granular_jax.dem.io.save_checkpoint` saves ``sim`` with its stage ``sim.stage``,
    series and running profile sums). ``resume`` = dict(stage, series, sums) of such a
    checkpoint (:func:`granular_jax.dem.io.load_checkpoint`, ``sim`` loaded from it exactly)
    continues the run bit for bit. A blow-up raises :class:`BlowUpError` with ``sim`` at
    the last good chunk (a checkpoint of it is a consistent state).

    Returns the result: the steady statistics and ``profiles`` (steady), or
    theta_start_deg / theta_stop_deg (None if not detected), ``detected`` and
    ``t_detect_s`` (ramps); after a preflow ``ramp_start_u_top_m_s`` (the mean u_top over
    the trailing steadiness window the ramp started from; without the test: over the
    preflow's second half), ``preflow_s_used`` (how long it flowed) and ``preflow_drift``;
    ``simulated_s`` (of the last stage), ``n_reallocations``, ``stages``.
    ``sim`` holds the last stage's series (:func:`series_si`).
    """
    stages = _run_stages(protocol, preflow_s)
    first = 0 if resume is None else int(resume["stage"])
    out = {}
    for i in range(first, len(stages)):
        name = stages[i]
        stage_protocol = protocol.at_start() if name == "preflow" else protocol
        resumed = resume is not None and i == first
        sim.stage = i
        if resumed:
            sim.protocol, sim.series = stage_protocol, resume["series"]
        else:
            restart(sim, stage_protocol)
        dur = preflow_s if name == "preflow" else duration_s
        remaining = max(0.0, dur - sim.time_s)
        if name == "preflow" and steady_window_s > 0:
            pre = flow_until_steady(sim, preflow_s, window_s=steady_window_s, steady_tol=steady_tol, u_flow=u_flow,
                                    min_s=preflow_min_s, on_chunk=on_chunk, what="the pre-flow of the stop ramp")
            out.update(ramp_start_u_top_m_s=float(np.atleast_1d(pre["u_top_m_s"])[0]), preflow_s_used=sim.time_s,
                       preflow_drift=float(np.atleast_1d(pre["drift"])[0]), preflow_window_s=steady_window_s)
            continue
        if name == "steady":
            res = steady_measure(sim, remaining, window_start_s=0.5 * dur, steady_tol=steady_tol, u_flow=u_flow,
                                 sums=resume.get("sums") if resumed else None, on_chunk=on_chunk)
            out.update({k: v for k, v in res.items() if k != "sums"})
        elif remaining > 0:
            advance(sim, duration_s=remaining, on_chunk=on_chunk,
                    stop_when=_RampDone(window_s) if name == "ramp" else None)
        if name == "preflow":  # fixed duration (steady_window_s = 0)
            u = series_si(sim)["u_top_m_s"]
            out.update(ramp_start_u_top_m_s=float(np.mean(u[len(u) // 2:])), preflow_s_used=sim.time_s)
    ss = series_si(sim)
    if stages[-1] == "ramp":
        det, _, _ = _detection(sim, window_s)
        f = int(det[0])
        key = f"theta_{protocol.columns()['protocol']}_deg"
        out[key] = float(ss["theta_deg"][f]) if f >= 0 else None
        out["detected"] = f >= 0
        out["t_detect_s"] = float(ss["t_s"][f]) if f >= 0 else None
    out["simulated_s"] = float(ss["t_s"][-1])
    out["n_reallocations"] = sim.n_realloc
    out["stages"] = stages
    return out
