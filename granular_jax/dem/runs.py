"""The driver and the protocols: steady, start and stop runs, single or as a vmapped batch.

The driver advances a :class:`Sim` chunk by chunk (a chunk = ``blocks_per_chunk`` blocks of
``block_steps`` steps, one jitted call). After each chunk it checks, outside jit:
- overflow of any neighbour table -> reallocate with 1.25x capacity from the state at the
  chunk start, carrying history by pair, and redo the chunk;
- stale tables (a grain moved more than skin/2 within a block) -> halve block_steps, redo;
- NaN/inf or grains leaving the domain -> :class:`BlowUpError` naming the likely cause; the
  state of the last good chunk is kept (``sim`` is not advanced) for the checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..protocol import STOP_U_DEM, START_U_T, Protocol
from .integrate import State, initial_state, run_blocks_batch, run_blocks_jit
from .measure import observe, profile_sums_jit, add_sums, profiles
from .neighbors import allocate, capacities
from .system import Chute, Law, Units


class BlowUpError(RuntimeError):
    """The simulation produced NaN/inf or lost grains; the message names the likely cause."""


def constant_angle(theta_deg: float) -> Protocol:
    """A 'protocol' with theta_dot = 0: the shared theta(t) definition at a fixed angle."""
    return Protocol(theta0=jnp.deg2rad(jnp.asarray(float(theta_deg))), theta_dot=jnp.asarray(0.0),
                    u_threshold=jnp.asarray(0.0), is_stop=jnp.asarray(0.0))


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
    schedule: str = "fixed"
    batched: bool = False
    chunk: int = 0
    series: dict = dataclasses.field(default_factory=dict)
    n_realloc: int = 0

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
            min_capacity=None, exact_capacity=False, force=None, torque=None, n_sliding=None) -> Sim:
    """Allocate the tables and evaluate forces. history: an old Contacts to carry springs
    from (pair-matched). force/torque/n_sliding: restore exactly (checkpoints)."""
    batched = pos.ndim == 3
    contacts, _ = allocate(pos, chute, skin, old=history, min_capacity=min_capacity, exact=exact_capacity)
    tu = units.time
    if batched:
        st = jax.vmap(lambda p, v, w, c, ch, l, pr: initial_state(p, v, w, c, ch, l, pr, tu, step))(
            pos, vel, omega, contacts, chute, law, protocol)
    else:
        st = initial_state(pos, vel, omega, contacts, chute, law, protocol, tu, step)
    if force is not None:
        st = eqx.tree_at(lambda s: (s.force, s.torque, s.n_sliding), st,
                         (jnp.asarray(force, pos.dtype), jnp.asarray(torque, pos.dtype),
                          jnp.asarray(n_sliding, jnp.int32)))
    return Sim(st, chute, law, protocol, units, skin, block_steps, blocks_per_chunk, schedule, batched)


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


def advance(sim: Sim, n_chunks: int, *, on_chunk: Callable | None = None,
            stop_when: Callable | None = None) -> Sim:
    """Run up to ``n_chunks`` chunks, in place. ``on_chunk(sim, series_chunk)`` after each good
    chunk (checkpoints, progress); ``stop_when(sim) -> bool`` ends the loop early."""
    tu = sim.units.time
    for _ in range(int(n_chunks)):
        while True:
            kw = dict(observe=observe, n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps,
                      skin=sim.skin, schedule=sim.schedule)
            fn = run_blocks_batch if sim.batched else run_blocks_jit
            new, ser, flags = fn(sim.state, sim.chute, sim.law, sim.protocol, tu, **kw)
            flags = jax.device_get(flags)
            if np.any(flags["overflow"]):  # checked first: an overflowed chunk is not physics
                k, p, c = capacities(sim.state.contacts)
                grow = (int(math.ceil(1.25 * k)) + 1, int(math.ceil(1.25 * p)) + 2, int(math.ceil(1.25 * c)) + 1)
                contacts, _ = allocate(sim.state.pos, sim.chute, sim.skin, old=sim.state.contacts,
                                       min_capacity=grow)
                sim.state = eqx.tree_at(lambda s: s.contacts, sim.state, contacts)
                sim.n_realloc += 1
                continue
            if np.any(flags["stale"]):
                if sim.block_steps <= 1:
                    raise BlowUpError("grains move more than skin/2 in one step: blow-up or skin too small")
                sim.block_steps = max(1, sim.block_steps // 2)
                continue
            if np.any(flags["nonfinite"]) or np.any(flags["escaped"]):
                raise BlowUpError(_blowup_message(sim, flags))
            break
        sim.state = new
        sim.chunk += 1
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


def series_si(sim: Sim) -> dict:
    """The recorded series in SI: t [s], theta [deg], u_top [m/s], ke [J], n_sliding, z_max [m]."""
    if not sim.series:
        return {}
    s = {k: np.concatenate(v, axis=0) for k, v in sim.series.items()}
    u = sim.units
    dt = np.asarray(sim.law.dt)
    t = s["step"] * (dt if not sim.batched else dt[None, :]) * u.time
    p = jax.tree_util.tree_map(np.asarray, sim.protocol)
    theta = np.rad2deg(p.theta0 + p.theta_dot * t)
    return dict(t=t, theta=theta, u_top=s["u_top"] * u.velocity, ke=s["ke"] * u.mass * u.velocity**2,
                n_sliding=s["n_sliding"], z_max=s["z_max"] * u.length)


def chunks_for(sim: Sim, duration_s: float) -> int:
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    return max(1, int(math.ceil(duration_s / (dt_s * sim.steps_per_chunk))))


def running_mean(x, n):
    """Trailing mean over n samples (axis 0); first samples average what exists."""
    x = np.asarray(x, float)
    c = np.cumsum(x, axis=0)
    out = np.empty_like(c)
    out[:n] = c[:n] / np.arange(1, min(n, len(x)) + 1).reshape((-1,) + (1,) * (x.ndim - 1))[: len(out[:n])]
    if len(x) > n:
        out[n:] = (c[n:] - c[:-n]) / n
    return out


def detect(sim: Sim, window_s: float):
    """Per member: (index of first block where the windowed u_top crosses the threshold, or -1)."""
    s = series_si(sim)
    if not s:
        return None
    t = s["t"]
    dt_block = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time * sim.block_steps
    nwin = max(1, int(round(window_s / dt_block)))
    u = running_mean(s["u_top"], nwin)
    p = jax.tree_util.tree_map(np.asarray, sim.protocol)
    if sim.batched:
        thr, stop = p.u_threshold[None, :], p.is_stop[None, :] > 0.5
    else:
        thr, stop = p.u_threshold, p.is_stop > 0.5
    hit = np.where(stop, u <= thr, u >= thr)
    if hit.ndim == 1:
        hit = hit[:, None]
    first = np.where(hit.any(axis=0), hit.argmax(axis=0), -1)
    return first, u, t


def ramp(sim: Sim, *, window_s=0.01, max_duration_s=60.0, on_chunk=None) -> dict:
    """Start or stop run: advance until every member detects (windowed u_top crosses u_t /
    u_stop) or theta passes +-80 deg, or max_duration_s. Returns theta at detection [deg]."""

    def done(s):
        first, _, _ = detect(s, window_s)
        return bool(np.all(first >= 0)) or abs(s.theta_deg()) > 80
    n = chunks_for(sim, max_duration_s)
    advance(sim, n, on_chunk=on_chunk, stop_when=done)
    first, u_win, t = detect(sim, window_s)
    s = series_si(sim)
    th = s["theta"] if s["theta"].ndim == 2 else s["theta"][:, None]
    theta_det = np.where(first >= 0, th[np.maximum(first, 0), np.arange(th.shape[1])], np.nan)
    return dict(theta_detect_deg=theta_det, detected=first >= 0, u_top_window=u_win)


def steady_measure(sim: Sim, duration_s: float, *, transient_fraction=0.5, dz=1.0, on_chunk=None,
                   window_start_block: int | None = None):
    """Steady run: advance ``duration_s``; the last (1 - transient_fraction) of it is the
    measurement window. Steady is judged by comparing the mean u_top of the two halves of the
    window (``drift`` = relative difference; reported, < 0.05 called steady). Profiles are
    coarse-grained over x and over snapshots taken after every chunk in the window.
    Single system only (profiles); batches use :func:`ensemble_steady`."""
    n = chunks_for(sim, duration_s)
    n_tr = int(round(transient_fraction * n))
    zmax = float(np.max(np.asarray(sim.state.pos[..., 1]))) + 6.0
    edges = jnp.arange(0.0, zmax + dz, dz, dtype=sim.state.pos.dtype)
    acc = {"sums": None}

    start_chunk = sim.chunk
    n_before = sum(len(v) for v in sim.series.get("u_top", []))

    def cb(s, ser):
        if s.chunk > start_chunk + n_tr and not s.batched:
            acc["sums"] = add_sums(acc["sums"], profile_sums_jit(s.state, s.chute, s.law, edges))
        if on_chunk is not None:
            on_chunk(s, ser)

    advance(sim, n, on_chunk=cb)
    s = series_si(sim)
    i0 = n_before + n_tr * sim.blocks_per_chunk if window_start_block is None else window_start_block
    u = s["u_top"][i0:]
    half = len(u) // 2
    m1, m2 = u[:half].mean(axis=0), u[half:].mean(axis=0)
    res = dict(u_top_m_s=u.mean(axis=0), u_top_std_m_s=u.std(axis=0),
               drift=np.abs(m2 - m1) / np.maximum(np.abs(u.mean(axis=0)), 1e-12),
               window_s=(s["t"][i0], s["t"][-1]))
    res["steady"] = res["drift"] < 0.05
    if acc["sums"] is not None:
        theta = np.deg2rad(sim.theta_deg())
        res["profiles"] = profiles(jax.device_get(acc["sums"]), np.asarray(edges), sim.chute.lx, theta)
    return res


def stack_members(items):
    """Stack a list of pytrees along a new leading axis (packings -> a vmapped batch)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *items)


def bagnold_fit(z, u, h, z_base, lo=0.2, hi=0.8):
    """Fit u(h) - u(z) = A (h - z)^p over the bulk (z_base + lo H < z < z_base + hi H,
    H = h - z_base) by least squares in log-log; returns (p, A, r2). Bagnold: p = 3/2."""
    z, u = np.asarray(z), np.asarray(u)
    H = h - z_base
    sel = (z > z_base + lo * H) & (z < z_base + hi * H) & np.isfinite(u)
    u_h = np.interp(h, z[np.isfinite(u)], u[np.isfinite(u)])
    y = u_h - u[sel]
    x = h - z[sel]
    ok = y > 0
    lx, ly = np.log(x[ok]), np.log(y[ok])
    p, la = np.polyfit(lx, ly, 1)
    pred = p * lx + la
    r2 = 1 - np.sum((ly - pred) ** 2) / np.sum((ly - ly.mean()) ** 2)
    return float(p), float(np.exp(la)), float(r2)


__all__ = ["Sim", "new_sim", "advance", "ramp", "steady_measure", "series_si", "BlowUpError",
           "constant_angle", "stack_members", "bagnold_fit", "START_U_T", "STOP_U_DEM"]
