"""The driver and the protocols: steady, start and stop runs, single or as a vmapped batch.

The driver advances a :class:`Sim` chunk by chunk (a chunk = ``blocks_per_chunk`` blocks of
``block_steps`` steps, one jitted call). After each chunk it checks, outside jit:
- overflow of any neighbour table -> reallocate with 1.25x capacity from the state at the
  chunk start, carrying history by pair, and redo the chunk;
- stale tables (motion since the rebuild beyond what the skin covers, see
  :func:`granular_jax.dem.integrate.motion_ratio`) -> halve block_steps, redo; a chunk whose
  blocks used less than ``GROW_BELOW`` of the skin doubles block_steps for the next chunk
  (up to ``max_block_steps``), so a flow that slows down rebuilds less often again;
- NaN/inf or grains leaving the domain -> :class:`BlowUpError` naming the likely cause; the
  state of the last good chunk is kept (``sim`` is not advanced) for the checkpoint.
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

from ..protocol import STOP_U_DEM, START_U_T, Protocol
from .integrate import State, initial_state, initial_state_jit, run_blocks_batch, run_blocks_jit
from .measure import add_sums, observe, profile_sums_batch_jit, profile_sums_jit, profiles
from .neighbors import History, allocate, capacities, grown_capacities
from .system import Chute, Law, Units


GROW_BELOW = 0.4  # motion ratio under which the next chunk runs blocks twice as long
MAX_BLOCK_STEPS = 200  # default cap on block_steps: bounds the spacing of the recorded series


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
    max_block_steps: int = MAX_BLOCK_STEPS
    schedule: str = "fixed"
    batched: bool = False
    chunk: int = 0
    series: dict = dataclasses.field(default_factory=dict)
    n_realloc: int = 0
    n_stale: int = 0  # chunks redone with shorter blocks
    profile_sums: object = None  # running ProfileSums of a steady measurement (checkpointed)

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
            max_block_steps=MAX_BLOCK_STEPS, min_capacity=None, exact_capacity=False, force=None, torque=None,
            n_sliding=None) -> Sim:
    """Allocate the tables and evaluate forces. history: an old Contacts to carry springs
    from (pair-matched). force/torque/n_sliding: restore exactly (checkpoints)."""
    batched = pos.ndim == 3
    contacts, _ = allocate(pos, chute, skin, old=history, min_capacity=min_capacity, exact=exact_capacity)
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
            kw = dict(observe=observe, n_blocks=sim.blocks_per_chunk, block_steps=sim.block_steps,
                      skin=sim.skin, schedule=sim.schedule)
            fn = run_blocks_batch if sim.batched else run_blocks_jit
            new, ser, flags = fn(sim.state, sim.chute, sim.law, sim.protocol, tu, **kw)
            flags = jax.device_get(flags)
            if np.any(flags["overflow"]):  # checked first: an overflowed chunk is not physics
                grow = grown_capacities(new.contacts)
                if grow == capacities(sim.state.contacts):  # flagged but no bit set: grow all
                    k, p, c = grow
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
                sim.n_stale += 1
                continue
            if np.any(flags["nonfinite"]) or np.any(flags["escaped"]):
                raise BlowUpError(_blowup_message(sim, flags))
            break
        sim.state = new
        sim.chunk += 1
        if float(np.max(flags["motion"])) < GROW_BELOW and sim.block_steps < sim.max_block_steps:
            sim.block_steps = min(2 * sim.block_steps, sim.max_block_steps)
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


def running_mean(x, t, window):
    """Trailing mean over the samples within ``window`` of each sample's time, t - window < t_k
    <= t (axis 0; t: (n,) increasing sample times, possibly unevenly spaced)."""
    x = np.asarray(x, float)
    t = np.asarray(t, float)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    lo = np.searchsorted(t, t - window, side="right")
    lo = np.minimum(lo, np.arange(len(t)))
    cnt = (np.arange(len(t)) + 1 - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return (c[1:] - c[lo]) / cnt


def detect(sim: Sim, window_s: float):
    """Per member: (index of first block where the windowed u_top crosses the threshold, or -1)."""
    s = series_si(sim)
    if not s:
        return None
    t = s["t"]
    u = running_mean(s["u_top"], t if t.ndim == 1 else t[:, 0], window_s)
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
    advance(sim, duration_s=max_duration_s, on_chunk=on_chunk, stop_when=done)
    first, u_win, t = detect(sim, window_s)
    s = series_si(sim)
    th = s["theta"] if s["theta"].ndim == 2 else s["theta"][:, None]
    theta_det = np.where(first >= 0, th[np.maximum(first, 0), np.arange(th.shape[1])], np.nan)
    return dict(theta_detect_deg=theta_det, detected=first >= 0, u_top_window=u_win)


def steady_measure(sim: Sim, duration_s: float, *, transient_fraction=0.5, dz=1.0, on_chunk=None,
                   window_start_block: int | None = None, sums=None, window_start_s: float | None = None):
    """Steady run: advance ``duration_s`` of simulated time; the last (1 - transient_fraction)
    of it is the measurement window. Steady is judged by comparing the mean u_top of the two
    halves of the window (``drift`` = relative difference; reported, < 0.05 called steady).
    Profiles are coarse-grained over x and over snapshots taken after every chunk that ends
    in the window. ``window_start_s`` (simulated time of the window start, overriding
    transient_fraction) and ``sums`` (profile sums accumulated so far, kept in
    ``sim.profile_sums`` after every chunk for checkpoints) continue an interrupted
    measurement exactly (resume: the window and the profiles then cover the whole run, not
    only what follows the resume). ``window_start_block``: an explicit series index.
    For a batch the u_top statistics are per member and the profiles are the ensemble
    average over members (same L_x)."""
    t_start = sim.time_s
    t_window = t_start + transient_fraction * float(duration_s) if window_start_s is None else float(window_start_s)
    # bins up to the escape bound lz - 3 (fixed by the chute, so that a resumed measurement
    # has the same bins); empty bins above the layer are trimmed from the profiles
    nbin = int(math.ceil((sim.chute.lz - 3.0) / dz))
    edges = jnp.asarray(np.arange(nbin + 1) * dz, sim.state.pos.dtype)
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
    if window_start_block is None:
        t_rec = s["t"][n_before:] if s["t"].ndim == 1 else s["t"][n_before:, 0]
        i0 = n_before + int(np.searchsorted(t_rec, t_window * (1 + 1e-12), side="left"))
    else:
        i0 = window_start_block
    u = s["u_top"][i0:]
    half = len(u) // 2
    m1, m2 = u[:half].mean(axis=0), u[half:].mean(axis=0)
    res = dict(u_top_m_s=u.mean(axis=0), u_top_std_m_s=u.std(axis=0),
               drift=np.abs(m2 - m1) / np.maximum(np.abs(u.mean(axis=0)), 1e-12),
               window_s=(s["t"][i0], s["t"][-1]))
    res["steady"] = res["drift"] < 0.05
    if acc["sums"] is not None:
        theta = np.deg2rad(sim.theta_deg())
        res["sums"] = jax.device_get(acc["sums"])
        pr = profiles(res["sums"], np.asarray(edges), sim.chute.lx, theta)
        mass = np.asarray(res["sums"].mass)
        occupied = np.nonzero(mass > 1e-9 * mass.max())[0]
        keep = min(len(pr["z"]), (occupied[-1] + 2) if occupied.size else 1)
        res["profiles"] = {k: v[:keep] for k, v in pr.items()}
    return res


def stack_sims(sims, protocol: Protocol | None = None) -> Sim:
    """Several single-system Sims with the same grain count (packings of different seeds:
    the count depends on h and L_x only) as one vmapped batch, starting at step 0.

    The box height becomes the largest member's (a static field), tables are reallocated
    for the batch at the widest member's capacities, and each member's contact history is
    carried over by pair. ``protocol``: one for all members (default: each member's own).
    """
    n = {s.chute.n for s in sims}
    nb = {s.chute.n_base for s in sims}
    lx = {s.chute.lx for s in sims}
    if len(n) != 1 or len(nb) != 1 or len(lx) != 1 or any(s.batched for s in sims):
        raise ValueError("stack_sims: members must be single systems with the same grain count, base and L_x")
    n, nb, lx = n.pop(), nb.pop(), lx.pop()
    lz = max(s.chute.lz for s in sims)
    chutes = [Chute(s.chute.radius, s.chute.inv_mass, s.chute.inv_inertia, nb, lx, lz) for s in sims]
    caps = [capacities(s.state.contacts) for s in sims]
    k, p = max(c[0] for c in caps), max(c[1] for c in caps)

    def pad(a, width, fill):
        a = jnp.asarray(a)
        extra = width - a.shape[-1]
        return a if extra == 0 else jnp.concatenate(
            [a, jnp.full(a.shape[:-1] + (extra,), fill, a.dtype)], axis=-1)

    hist = stack_members([History(pad(s.state.contacts.nbrs.idx, k, n), pad(s.state.contacts.shear, k, 0),
                                  pad(s.state.contacts.bi, p, n), pad(s.state.contacts.bk, p, n),
                                  pad(s.state.contacts.bshear, p, 0)) for s in sims])
    prot = stack_members([protocol if protocol is not None else s.protocol for s in sims])
    st = [s.state for s in sims]
    s0 = sims[0]
    return new_sim(stack_members([x.pos for x in st]), stack_members([x.vel for x in st]),
                   stack_members([x.omega for x in st]), stack_members(chutes), stack_members([s.law for s in sims]),
                   prot, s0.units, skin=s0.skin, block_steps=min(s.block_steps for s in sims),
                   blocks_per_chunk=s0.blocks_per_chunk, schedule=s0.schedule, history=hist,
                   max_block_steps=s0.max_block_steps,
                   min_capacity=(k, p, max(c[2] for c in caps)))


def _mean_std(x):
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    m = float(np.mean(x[ok])) if ok.any() else float("nan")
    sd = float(np.std(x[ok], ddof=1)) if ok.sum() > 1 else float("nan")
    return m, sd


def ensemble_ramp(sims, protocol: Protocol, *, window_s=0.01, max_duration_s=60.0, on_chunk=None) -> dict:
    """Start or stop runs of several packings (same grain count) as one vmapped batch (the
    paper repeats every start run from 4 packings). Returns per-member ``theta_deg`` (NaN if
    not detected), ``mean_deg`` and ``std_deg`` (sample standard deviation, ddof = 1, over
    the detected members), ``detected`` and the batched ``sim``."""
    batch = stack_sims(sims, protocol)
    r = ramp(batch, window_s=window_s, max_duration_s=max_duration_s, on_chunk=on_chunk)
    th = np.asarray(r["theta_detect_deg"], float)
    m, sd = _mean_std(th)
    return dict(theta_deg=th, mean_deg=m, std_deg=sd, detected=np.asarray(r["detected"]), sim=batch)


def ensemble_steady(sims, theta_deg: float, duration_s: float, *, transient_fraction=0.5, on_chunk=None) -> dict:
    """Steady runs of several packings at one angle as one vmapped batch: per-member u_top
    over the window (the last 1 - transient_fraction of the run), its mean and sample
    standard deviation over members [m/s], and each member's drift (see steady_measure)."""
    batch = sims if isinstance(sims, Sim) else stack_sims(sims)
    if not batch.batched:
        raise ValueError("ensemble_steady: needs a batch (a list of Sims or a batched Sim)")
    batch.protocol = stack_members([constant_angle(theta_deg)] * np.asarray(batch.state.step).shape[0])
    r = steady_measure(batch, duration_s, transient_fraction=transient_fraction, on_chunk=on_chunk)
    m, sd = _mean_std(r["u_top_m_s"])
    return dict(r, mean_m_s=m, std_m_s=sd, sim=batch)


def stack_members(items):
    """Stack a list of pytrees along a new leading axis (packings -> a vmapped batch)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *items)


def bagnold_fit(z, u, phi, z_base=1.5, lo=0.2, hi=0.8, p_range=(0.3, 4.0)) -> dict:
    """Fit the steady profile to u(z) = u_s - A x(z)^p over the bulk; Bagnold: p = 3/2.

    z, u, phi: (n_bins,) bin centres [d], velocity, solid fraction of a coarse-grained profile
    (uniform bins). x is the overburden depth, the mass above z in units of the bulk phi,
    x(z_k) = dz (phi_k / 2 + sum_{j>k} phi_j) / phi_bulk (phi_bulk: median phi over bins with
    phi > 0.3 above z_base + 1.5 d), so that p is the exponent of u against the pressure
    P = rho phi_bulk g cos(theta) x that mu(I) relates it to (gamma_dot ~ sqrt(P) at constant I).
    Unlike h - z it needs no surface height, and u_s is fitted rather than read at a surface,
    so the dilute, fast top layer does not bend the fit. Bulk: lo H < x < hi H with H =
    x(z_base), the depth of the layer above the base. Least squares in u: linear in (u_s, A)
    for each p, p by a grid search refined by golden section over ``p_range``.
    Returns dict(p, A, u_s, r2, H, n, x, fitted): r2 of u over the n fitted bins, x (n_bins,)
    the depth of every bin, fitted (n_bins,) the bins used.
    """
    z, u, phi = (np.asarray(v, float) for v in (z, u, phi))
    phi0 = np.nan_to_num(phi)
    dz = float(np.median(np.diff(z)))
    bulk = np.median(phi0[(z > z_base + 1.5) & (phi0 > 0.3)])
    above = np.concatenate([np.cumsum(phi0[::-1])[::-1][1:], [0.0]])
    x = dz * (0.5 * phi0 + above) / bulk
    H = float(np.interp(z_base, z, x))
    sel = (x > lo * H) & (x < hi * H) & np.isfinite(u)
    xs, us = x[sel], u[sel]
    if xs.size < 4:
        raise ValueError(f"bagnold_fit: only {xs.size} bulk bins (need 4)")

    def solve(p):
        m = np.stack([np.ones_like(xs), -xs**p], 1)
        coef, *_ = np.linalg.lstsq(m, us, rcond=None)
        return coef, float(np.sum((m @ coef - us) ** 2))

    grid = np.linspace(*p_range, 75)
    k = int(np.argmin([solve(p)[1] for p in grid]))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(60):
        c, d = b - g * (b - a), a + g * (b - a)
        if solve(c)[1] < solve(d)[1]:
            b = d
        else:
            a = c
    p = 0.5 * (a + b)
    (u_s, amp), sse = solve(p)
    r2 = 1.0 - sse / float(np.sum((us - us.mean()) ** 2))
    return dict(p=float(p), A=float(amp), u_s=float(u_s), r2=float(r2), H=H, n=int(xs.size), x=x, fitted=sel)


__all__ = ["Sim", "new_sim", "advance", "ramp", "steady_measure", "series_si", "BlowUpError",
           "constant_angle", "stack_members", "bagnold_fit", "stack_sims", "ensemble_ramp", "ensemble_steady",
           "START_U_T", "STOP_U_DEM"]
