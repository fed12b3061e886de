"""The laboratory protocol in the DEM (paper Section III, Figs 5-6): an open chute that erodes.

Layout (internal units: x from the upper end, z from the bottom of the base, lengths in d):

- the chute, 0 <= x < L, on the rough base of :mod:`~granular_jax.dem.prepare` (the base
  runs along the whole box period);
- a closed rough upper wall: a column of fixed 1 d grains centred at x = -0.5 (the box is
  x-periodic with period lx = L + :data:`GAP`, so that is x = lx - 0.5), its face at x = 0;
- an open lower end at x = L: after every chunk the grains whose centre is at x >= L leave the
  dynamics (:meth:`OpenEnd.remove_outflow`). They are *parked*: fixed (inverse mass 0) with
  zero velocity at their own site of a lattice above the flow (pitch :data:`PARK_PITCH` >
  the largest diameter, so parked grains never touch), so every shape stays static (no
  recompilation) and removed + remaining = initial exactly. In one chunk a grain moves at
  most u_max dt n_steps (about 2 d at 1.5 m/s, 1000 steps of 1.4 us), well inside the gap
  between the end and the wall's periodic image (GAP = 8 d), so the two ends never meet;
- while the layer is prepared (:func:`prepare_open`) a gate closes the lower end: a second
  fixed column at x = L + 0.5; :meth:`OpenEnd.open_gate` parks it when the run begins.

Grain order: base | upper wall | gate | mobile. Everything in the package that moves or
measures grains treats ``inv_mass > 0`` as mobile, so walls and parked grains are inert.

The camera (centre x_c, width w, :meth:`OpenEnd.with_camera`): the run records as ``u_top``
the surface velocity of :func:`~granular_jax.dem.measure.u_top` restricted to the 1 d surface
bins whose centres lie in [x_c - w/2, x_c + w/2], and as ``h_cam`` the thickness there, the
window's grain mass over rho phi_ref d w (the package's definition of h); also, on
``n_xbins`` bins along the chute, the surface velocity ``u_x`` and thickness ``h_x`` (the
spatio-temporal picture of Fig. 5c and the deposit's profile).

Protocol (:func:`erosion`, the same as :mod:`granular_jax.continuum.erosion`): at rest at
14.3 deg, the gate opens, tilt at theta_dot; detection when the camera's windowed u_top
reaches u_t -> theta_start; the angle is then held; the run ends when the windowed u_top
falls to u_stop -> t_stop, h_stop = h_cam then.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_positive, check_range
from ..protocol import DETECT_WINDOW_S, LAB_THETA0_DEG, THETA_LIMIT_DEG, Protocol, first_detection, running_mean
from .measure import kinetic_energy, surface_mask
from .neighbors import dense_capacities
from .prepare import at_rest, check_geometry, grain_count, make_base, pour_positions, truncated_gaussian
from .driver import advance, restart
from .errors import BlowUpError
from .series import series_si
from .sim import Sim, new_sim
from .system import Chute, Law, Units

GAP = 8.0  # d: box period = L + GAP; the lower end and the upper wall's periodic image stay this far apart
PARK_PITCH = 1.3  # d: parking lattice pitch (> the largest diameter, 1.2 d: parked grains never touch)
WALL_PITCH = 1.001  # d: 1 d wall grains, centre to centre (never touching each other: no inert forces)
LENGTH_MIN = 20.0  # d
N_XBINS = 10  # bins along the chute of the u_x, h_x series
DRAINED_FRACTION = 0.25  # a ramp gives up once h_cam < this x its initial value (as the continuum)
PHASES = ("ramp", "held", "stopped", "gave_up")  # the per-sample phase of an erosion run (series "phase")


@dataclasses.dataclass(frozen=True)
class OpenEnd:
    """An open chute's layout (static; internal units) and its camera.

    length: L [d]; lx: box period L + GAP [d]; n_base, n_wall, n_gate: grain counts of the
    base, the upper wall and the gate (mobile grains follow); park_z0: height of the first
    parking row [d]; camera, window: x_c and w [d]; phi_ref: the solid fraction of the
    thickness definition; n_xbins: bins of the u_x, h_x series.
    """

    length: float
    lx: float
    n_base: int
    n_wall: int
    n_gate: int
    park_z0: float
    camera: float
    window: float
    phi_ref: float = 0.52
    n_xbins: int = N_XBINS

    @property
    def first_mobile(self) -> int:
        return self.n_base + self.n_wall + self.n_gate

    def with_camera(self, camera: float | None = None, window: float | None = None) -> OpenEnd:
        """The same chute seen by another camera (x_c, w in d; None keeps the current one)."""
        c = self.camera if camera is None else float(camera)
        w = self.window if window is None else float(window)
        check_range("camera", c, 0.0, self.length, f"d (inside the chute of length {self.length:g} d)")
        check_range("camera-width", w, 0.0, 2 * min(c, self.length - c), "d (the window must lie inside the chute)")
        return dataclasses.replace(self, camera=c, window=w)

    def to_meta(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_meta(cls, meta: dict) -> OpenEnd:
        return cls(**meta)

    def observer(self):
        """The per-block observables of :func:`observe_open` for this camera (one function
        object per camera, so the jitted driver compiles once per camera)."""
        return _observer(self.camera - 0.5 * self.window, self.camera + 0.5 * self.window, self.length,
                         self.n_xbins, self.phi_ref)

    # ------------------------------------------------------------------ parking

    def sites(self, k0: int, count: int) -> np.ndarray:
        """Parking sites k0 .. k0 + count - 1, (count, 2) [d]: rows of floor(lx / PARK_PITCH)."""
        per_row = int(self.lx // PARK_PITCH)
        k = np.arange(k0, k0 + count)
        return np.stack([(k % per_row + 0.5) * self.lx / per_row, self.park_z0 + (k // per_row) * PARK_PITCH], 1)

    def _parked(self, pos, inv_mass):
        """(N,) parked grains: gate or mobile, fixed, on the parking lattice."""
        idx = np.arange(pos.shape[0])
        return (idx >= self.n_base + self.n_wall) & (inv_mass == 0) & (pos[:, 1] >= self.park_z0 - 0.5)

    def _park(self, sim: Sim, select) -> tuple[Sim, int]:
        """Park the grains ``select(b, pos, inv_mass) -> (N,) bool`` of every member. Returns
        (the Sim with them parked, how many were parked in all members)."""
        pos, vel, omega = (np.array(a) for a in (sim.state.pos, sim.state.vel, sim.state.omega))
        inv_m, inv_i = np.array(sim.chute.inv_mass), np.array(sim.chute.inv_inertia)
        one = pos.ndim == 2
        if one:
            pos, vel, omega, inv_m, inv_i = pos[None], vel[None], omega[None], inv_m[None], inv_i[None]
        total = 0
        for b in range(pos.shape[0]):
            sel = np.flatnonzero(select(b, pos[b], inv_m[b]))
            if sel.size == 0:
                continue
            k0 = int(np.sum(self._parked(pos[b], inv_m[b])))
            pos[b, sel] = self.sites(k0, sel.size)
            vel[b, sel], omega[b, sel], inv_m[b, sel], inv_i[b, sel] = 0.0, 0.0, 0.0, 0.0
            total += sel.size
        if total:
            sq = (lambda a: a[0]) if one else (lambda a: a)  # noqa: E731
            dt = sim.state.pos.dtype
            sim = sim.replace(
                state=eqx.tree_at(lambda s: (s.pos, s.vel, s.omega), sim.state,
                                  tuple(jnp.asarray(sq(a), dt) for a in (pos, vel, omega))),
                chute=eqx.tree_at(lambda c: (c.inv_mass, c.inv_inertia), sim.chute,
                                  (jnp.asarray(sq(inv_m), dt), jnp.asarray(sq(inv_i), dt))))
        return sim, total

    def remove_outflow(self, sim: Sim, last_good: Sim | None = None) -> Sim:
        """Park every mobile grain whose centre has passed the open end (x >= L); raise
        :class:`BlowUpError` (with ``last_good``) if a mobile grain rose into the parking
        zone. Called by :func:`granular_jax.dem.driver.advance` after every chunk. Returns the
        Sim with them parked."""
        z = np.asarray(sim.state.pos)[..., 1]
        act = np.asarray(sim.chute.inv_mass) > 0
        if np.any(act & (z > self.park_z0 - 2.0)):
            raise BlowUpError(f"DEM open chute at t = {sim.time_s:.4g} s: a grain rose above z = "
                              f"{self.park_z0 - 2:g} d into the parking zone of the removed grains (a violent "
                              "collision? the time step too large for the stiffness?)", last_good)
        return self._park(sim, lambda b, pos, im: (im > 0) & (pos[:, 0] >= self.length)
                          & (np.arange(pos.shape[0]) >= self.first_mobile))[0]

    def open_gate(self, sim: Sim) -> tuple[Sim, int]:
        """Park the gate's grains (the lower end opens). Returns (the Sim, how many moved)."""
        lo, hi = self.n_base + self.n_wall, self.first_mobile
        return self._park(sim, lambda b, pos, im: (np.arange(pos.shape[0]) >= lo) & (np.arange(pos.shape[0]) < hi)
                          & ~self._parked(pos, im))

    def accounting(self, sim: Sim) -> dict:
        """Grain counts per member ((B,) arrays for a batch): initial (mobile grains built),
        remaining (in the dynamics), removed (parked after leaving at x = L); remaining +
        removed = initial exactly."""
        pos, inv_m = np.asarray(sim.state.pos), np.asarray(sim.chute.inv_mass)
        mob = np.arange(pos.shape[-2]) >= self.first_mobile
        remaining = np.sum(mob & (inv_m > 0), axis=-1)
        removed = np.sum(mob & (inv_m == 0) & (pos[..., 1] >= self.park_z0 - 0.5), axis=-1)
        return dict(initial=np.full_like(remaining, int(mob.sum())), remaining=remaining, removed=removed)


@functools.lru_cache(maxsize=32)
def _observer(x0: float, x1: float, length: float, n_xbins: int, phi_ref: float):
    def observe_open(state, chute: Chute):
        return _observe_open(state, chute, x0, x1, length, n_xbins, phi_ref)
    return observe_open


def _observe_open(state, chute: Chute, x0, x1, length, n_xbins, phi_ref):
    """Per-block observables of an open chute (internal units): ``u_top`` the camera's surface
    velocity (surface bins of 1 d with centres in [x0, x1), each occupied bin weighing the
    same), ``h_cam`` its thickness (grain mass with centres in [x0, x1) over phi_ref (x1 -
    x0)), ``u_x``, ``h_x`` (n_xbins,) the same on bins along [0, L), ``n_active``, and ke,
    n_sliding, z_max, step as :func:`granular_jax.dem.measure.observe`."""
    pos, vel = state.pos, state.vel
    mob = chute.inv_mass > 0
    surf, b, nb = surface_mask(pos, chute)
    num = jax.ops.segment_sum(jnp.where(surf, vel[:, 0], 0.0), b, nb)
    cnt = jax.ops.segment_sum(surf.astype(vel.dtype), b, nb)
    occ = cnt > 0
    ub = num / jnp.where(occ, cnt, 1.0)
    centre = (jnp.arange(nb, dtype=pos.dtype) + 0.5) * (chute.lx / nb)
    cam = occ & (centre >= x0) & (centre < x1)
    u_cam = jnp.sum(jnp.where(cam, ub, 0.0)) / jnp.maximum(jnp.sum(cam), 1).astype(ub.dtype)
    width = length / n_xbins
    gb = jnp.clip((centre / width).astype(jnp.int32), 0, n_xbins - 1)
    inb = occ & (centre < length)
    u_x = jax.ops.segment_sum(jnp.where(inb, ub, 0.0), gb, n_xbins) / jnp.maximum(
        jax.ops.segment_sum(inb.astype(ub.dtype), gb, n_xbins), 1.0)
    m = jnp.where(mob, jnp.pi / 6 * (2 * chute.radius) ** 3, 0.0)
    x = pos[:, 0]
    m_cam = jnp.sum(jnp.where((x >= x0) & (x < x1), m, 0.0))
    gi = jnp.clip((x / width).astype(jnp.int32), 0, n_xbins - 1)
    m_x = jax.ops.segment_sum(jnp.where(x < length, m, 0.0), gi, n_xbins)
    return dict(step=state.step, u_top=u_cam, ke=kinetic_energy(vel, state.omega, chute), n_sliding=state.n_sliding,
                z_max=jnp.max(jnp.where(mob, pos[:, 1], -jnp.inf)), h_cam=m_cam / (phi_ref * (x1 - x0)),
                u_x=u_x, h_x=m_x / (phi_ref * width), n_active=jnp.sum(mob).astype(jnp.int32))


# ------------------------------------------------------------------ building and preparing


def build_open_chute(h: float, length: float, seed: int, polydispersity=0.2, phi_ref=0.52, dtype=jnp.float64,
                     camera: float | None = None, window: float | None = None):
    """(chute, positions, open_end) before pouring (internal units): base along lx = L + GAP,
    the upper wall and the gate, and N = round(phi_ref L h / E[m]) grains (h fixes N through
    the package's definition of h, as for the periodic chute) on a loose lattice in
    0.7 <= x < L - 0.7. Camera: centre L/2, width L/5 unless given [d]."""
    check_geometry(h, length)
    if float(length) < LENGTH_MIN:
        raise ValueError(f"length must be >= {LENGTH_MIN:g} d, got {float(length):g}")
    length = float(length)
    rng = np.random.default_rng(seed)
    lx = length + GAP
    db, xb, zb = make_base(lx, rng, polydispersity)
    n = grain_count(h, length, phi_ref, polydispersity)
    dm = truncated_gaussian(rng, n, half_width=polydispersity)
    inner = length - 1.4
    z0 = 3.0 + 0.6 + 0.1  # above the tallest base grain (2.5 d + 20 %) for the largest grain, jitter included
    pm = pour_positions(n, inner, dm, rng, z0=z0)
    pm[:, 0] += 0.7
    per_row = max(1, int(inner // 1.3))
    top = z0 + (math.ceil(n / per_row) - 1) * 1.3 + 0.05 + 0.6  # the loose lattice's top [d]
    n_wall = int(math.ceil((top + 1.0) / WALL_PITCH))
    zw = 0.5 + WALL_PITCH * np.arange(n_wall)
    wall = np.stack([np.full(n_wall, lx - 0.5), zw], 1)
    gate = np.stack([np.full(n_wall, length + 0.5), zw], 1)
    park_z0 = float(zw[-1] + 0.5 + 3.0)
    rows = int(math.ceil((n + n_wall) / int(lx // PARK_PITCH)))
    lz = float(math.ceil(park_z0 + rows * PARK_PITCH + 6.0))
    diam = np.concatenate([db, np.ones(2 * n_wall), dm])
    fixed = np.arange(diam.size) < len(db) + 2 * n_wall
    chute = Chute.build(diam, len(db), lx, lz, dtype, fixed=fixed)
    pos = np.concatenate([np.stack([xb, zb], 1), wall, gate, pm])
    oe = OpenEnd(length=length, lx=lx, n_base=len(db), n_wall=n_wall, n_gate=n_wall, park_z0=park_z0,
                 camera=0.5 * length, window=0.2 * length, phi_ref=float(phi_ref))
    oe = oe.with_camera(camera, window)
    return chute, jnp.asarray(pos, dtype), oe


def prepare_open(h: float, length: float, seed: int, law: Law, units: Units, *, pour_s=0.4, settle_s=1.0,
                 theta_deg=LAB_THETA0_DEG, rest_u=1e-4, polydispersity=0.2, phi_ref=0.52, dtype=jnp.float64,
                 on_chunk=None, log=print):
    """The laboratory fill, gate closed: pour at theta = 0 (until the rms and surface
    velocities are below 5 mm/s, at most pour_s), then settle at ``theta_deg`` (14.3 deg)
    until they are below ``rest_u`` [m/s] (at most settle_s). Returns (sim, info) with
    ``sim.open_end`` set; the gate stays closed until :func:`erosion` opens it."""
    chute, pos, oe = build_open_chute(h, length, seed, polydispersity, phi_ref, dtype)
    rng = np.random.default_rng(seed + 1)
    mob = np.arange(chute.n) >= oe.first_mobile
    vel = jnp.asarray(np.where(mob[:, None], rng.normal(0, 0.1, size=(chute.n, 2)), 0.0), dtype)
    sim = new_sim(pos, vel, jnp.zeros(chute.n, dtype), chute, law.astype(dtype), Protocol.constant(0.0), units,
                  min_capacity=dense_capacities(chute, 0.3))
    sim = sim.replace(open_end=oe)
    info = dict(h=float(h), length=float(length), lx=float(oe.lx), seed=int(seed), n_mobile=int(mob.sum()),
                n_base=chute.n_base, open=True, fill_deg=float(theta_deg))
    for name, theta, dur, u in (("pour", 0.0, pour_s, 5e-3), ("settle", theta_deg, settle_s, rest_u)):
        sim = advance(restart(sim, Protocol.constant(theta)), duration_s=dur, stop_when=at_rest(u), on_chunk=on_chunk)
        s = series_si(sim)
        info[f"{name}_s"] = float(s["t_s"][-1])
        log(f"{name} at {theta:g} deg: {info[f'{name}_s']:.3f} s, u_top = {float(s['u_top_m_s'][-1]):.2e} m/s")
    info["removed_while_filling"] = int(np.sum(oe.accounting(sim)["removed"]))
    info["h_cam_over_d"] = float(np.asarray(sim.series["h_cam"][-1]).reshape(-1)[-1])
    return sim, info


# ------------------------------------------------------------------ the erosion run


def erosion_protocol(rate_deg_s=1.0, u_t=0.1, theta0_deg=LAB_THETA0_DEG) -> Protocol:
    """The ramp of the laboratory protocol: from rest at theta0_deg, up at rate_deg_s, held at detection."""
    return Protocol.start(rate_deg_s, u_t, theta0_deg, hold=True)


class _Erosion:
    """The per-member state machine of :func:`erosion`, run after every chunk (the driver's
    ``after_chunk``, returning the new Sim): it records ``theta`` (the angle of every sample)
    and ``phase`` (:data:`PHASES` index) in ``sim.series`` (so checkpoints carry it and a
    resumed run rebuilds it from them), detects, holds the angle and ends the run. A ramp gives
    up past THETA_LIMIT_DEG, or once the camera's thickness fell below DRAINED_FRACTION of its
    first sample."""

    def __init__(self, sim: Sim, ramp: Protocol, u_stop: float, window_s: float):
        self.ramp, self.u_stop, self.window_s = ramp, float(u_stop), float(window_s)
        ph = sim.series.get("phase")
        n = int(np.asarray(sim.state.step).reshape(-1).size)
        self.phase = np.asarray(ph[-1])[-1].reshape(-1).astype(int).copy() if ph else np.zeros(n, int)

    def protocol_now(self, sim: Sim) -> Protocol:
        """The ramp with every member past its detection held at its last recorded angle."""
        held = self.phase >= 1
        if not held.any():
            return self.ramp
        last = np.asarray(sim.series["theta"][-1])[-1]
        p = self.ramp
        th0 = np.where(held, last, np.asarray(p.theta0, float))
        thd = np.where(held, 0.0, np.asarray(p.theta_dot, float))
        dt = jnp.asarray(p.theta0).dtype
        return eqx.tree_at(lambda q: (q.theta0, q.theta_dot), p,
                           (jnp.asarray(th0.reshape(np.shape(p.theta0)), dt),
                            jnp.asarray(thd.reshape(np.shape(p.theta_dot)), dt)))

    def __call__(self, sim: Sim) -> Sim:
        steps = np.asarray(sim.series["step"][-1])
        new = len(steps)
        dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
        t_new = steps * (np.asarray(sim.law.dt) * sim.units.time if steps.ndim == 2 else dt_s)
        p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), sim.protocol)
        theta_new = p.theta0 + p.theta_dot * t_new  # the angle of each sample
        sim = sim.replace(series=dict(sim.series, theta=tuple(sim.series.get("theta", ())) + (theta_new,)))
        span = (steps[-1].reshape(-1)[0] - steps[0].reshape(-1)[0]) * dt_s + self.window_s
        s = series_si(sim, last_s=span)
        t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
        u = s["u_top_m_s"]  # (n,) one system, (n, B) a batch (the protocol's leaves (B,))
        phase = np.repeat(self.phase[None], new, axis=0)
        start = len(t) - new
        hit_start, _ = first_detection(self.ramp, t, u, self.window_s, start=start)
        stop_rule = eqx.tree_at(lambda q: (q.is_stop, q.u_threshold), self.ramp,
                                (jnp.ones_like(self.ramp.is_stop), jnp.full_like(self.ramp.u_threshold, self.u_stop)))
        hit_stop, _ = first_detection(stop_rule, t, u, self.window_s, start=start)
        h_cam = np.asarray(sim.series["h_cam"][-1]).reshape(new, -1)
        h0 = np.asarray(sim.series["h_cam"][0])[0].reshape(-1)  # the camera's thickness at the first sample
        theta_deg = np.rad2deg(np.asarray(sim.series["theta"][-1]).reshape(new, -1))
        for b in range(len(self.phase)):
            if self.phase[b] == 0:
                k = hit_start[b] - start
                if hit_start[b] >= 0:
                    phase[k:, b] = self.phase[b] = 1
                    # the flow at the camera decays afterwards: a stop in this chunk only after the detection
                    later, _ = first_detection(stop_rule, t, u, self.window_s, start=hit_start[b] + 1)
                    if later[b] >= 0:
                        phase[later[b] - start:, b] = self.phase[b] = 2
                elif theta_deg[-1, b] > THETA_LIMIT_DEG or h_cam[-1, b] < DRAINED_FRACTION * h0[b]:
                    phase[:, b] = self.phase[b] = 3
            elif self.phase[b] == 1 and hit_stop[b] >= 0:
                phase[hit_stop[b] - start:, b] = self.phase[b] = 2
        phase = phase if steps.ndim == 2 else phase[:, 0]
        sim = sim.replace(series=dict(sim.series, phase=tuple(sim.series.get("phase", ())) + (phase,)))
        return sim.replace(protocol=self.protocol_now(sim))

    def done(self, sim: Sim) -> bool:
        return bool(np.all(self.phase >= 2))


def erosion(sim: Sim, ramp: Protocol, u_stop: float, max_s: float, *, window_s=DETECT_WINDOW_S, on_chunk=None,
            resume: dict | None = None) -> tuple[Sim, dict]:
    """The laboratory protocol on an open chute (``sim.open_end``, gate closed, at rest at the
    ramp's initial angle; or ``resume`` = dict(series) of a checkpoint of this run): open the
    gate, tilt (``ramp``: :func:`erosion_protocol`, a (batched) start ramp that holds), hold
    each member's angle at its detection, run until every member's windowed camera u_top
    falls to ``u_stop`` [m/s] (or the ramp gives up: past THETA_LIMIT_DEG or drained at the
    camera), at most ``max_s`` of simulated time. ``on_chunk(sim, series_chunk)`` after the
    driver's bookkeeping (checkpoints are consistent). Returns (the Sim at the end,
    :func:`erosion_result`)."""
    oe = sim.open_end
    if oe is None:
        raise ValueError("erosion: the packing is not an open chute (dem prepare --open)")
    check_positive("u_stop", u_stop, "m/s")
    check_positive("duration", max_s, "s")
    if resume is None:
        sim, _ = oe.open_gate(restart(sim, ramp))
    else:
        sim = sim.replace(series=resume["series"])
    drv = _Erosion(sim, ramp, u_stop, window_s)
    sim = sim.replace(protocol=drv.protocol_now(sim))
    if not drv.done(sim) and sim.time_s < max_s:
        sim = advance(sim, duration_s=max_s - sim.time_s, on_chunk=on_chunk, stop_when=drv.done, after_chunk=drv)
    return sim, erosion_result(sim, u_stop, window_s)


def open_series_si(sim: Sim) -> dict:
    """:func:`granular_jax.dem.series.series_si` plus the open chute's series: h_cam_over_d,
    n_active, phase, and u_x_m_s, h_x_over_d ((blocks, n_xbins) or (blocks, batch, n_xbins))."""
    s = series_si(sim)
    cat = {k: np.concatenate(v, axis=0) for k, v in sim.series.items() if k in ("h_cam", "n_active", "phase",
                                                                                  "u_x", "h_x")}
    s.update(h_cam_over_d=cat["h_cam"], n_active=cat["n_active"], u_x_m_s=cat["u_x"] * sim.units.velocity,
             h_x_over_d=cat["h_x"])
    if "phase" in cat:
        s["phase"] = cat["phase"]
    return s


def erosion_result(sim: Sim, u_stop: float, window_s: float = DETECT_WINDOW_S) -> dict:
    """Per member (lists for a batch, scalars for one system): detected, theta_start_deg (the
    angle at the detection sample), theta_hold_deg (the angle held: the chunk's end, within
    rate x chunk of it), t_start_s, stopped, t_stop_s, h_start_over_d (camera thickness at
    t = 0), h_stop_over_d (at t_stop), delta_h_over_d, the grain accounting (n_initial,
    n_remaining, n_removed), the final deposit along the chute (h_x_over_d, x_bins_m:
    centres), and where the motion began: onset_x_m, onset_t_s, the bin along the chute
    whose windowed surface velocity first reached u_t / 10 (Fig. 5c: at the lower end?)."""
    oe = sim.open_end
    s = open_series_si(sim)
    t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    two = lambda a: a if a.ndim >= 2 else a[:, None]  # noqa: E731
    phase, theta, h = two(s["phase"]), two(s["theta_deg"]), two(s["h_cam_over_d"])
    ux = s["u_x_m_s"] if s["u_x_m_s"].ndim == 3 else s["u_x_m_s"][:, None, :]
    hx = s["h_x_over_d"] if s["h_x_over_d"].ndim == 3 else s["h_x_over_d"][:, None, :]
    u_t = np.asarray(sim.protocol.u_threshold, float).reshape(-1)
    acc = oe.accounting(sim)
    xb = (np.arange(oe.n_xbins) + 0.5) * oe.length / oe.n_xbins * sim.units.length
    uxw = running_mean(ux.reshape(len(t), -1), t, window_s).reshape(ux.shape)
    rows = []
    for b in range(phase.shape[1]):
        det = np.flatnonzero(phase[:, b] >= 1)
        det = det[phase[det, b] <= 2]
        stp = np.flatnonzero(phase[:, b] == 2)
        i0 = int(det[0]) if det.size else -1
        i1 = int(stp[0]) if stp.size else -1
        moving = np.argwhere(uxw[:, b, :] >= 0.1 * u_t[min(b, len(u_t) - 1)])
        r = dict(detected=i0 >= 0, theta_start_deg=float(theta[i0, b]) if i0 >= 0 else None,
                 theta_hold_deg=float(theta[-1, b]) if i0 >= 0 else None,
                 t_start_s=float(t[i0]) if i0 >= 0 else None, stopped=i1 >= 0,
                 t_stop_s=float(t[i1]) if i1 >= 0 else None, h_start_over_d=float(h[0, b]),
                 h_stop_over_d=float(h[i1, b]) if i1 >= 0 else None,
                 n_initial=int(np.atleast_1d(acc["initial"])[b]), n_remaining=int(np.atleast_1d(acc["remaining"])[b]),
                 n_removed=int(np.atleast_1d(acc["removed"])[b]), u_stop_m_s=float(u_stop),
                 h_x_over_d=[float(v) for v in hx[-1, b]], x_bins_m=[float(v) for v in xb],
                 onset_x_m=float(xb[moving[0, 1]]) if moving.size else None,
                 onset_t_s=float(t[moving[0, 0]]) if moving.size else None,
                 camera_m=oe.camera * sim.units.length, window_m=oe.window * sim.units.length,
                 length_m=oe.length * sim.units.length, simulated_s=float(t[-1]))
        r["delta_h_over_d"] = r["h_start_over_d"] - r["h_stop_over_d"] if i1 >= 0 else None
        rows.append(r)
    if not sim.batched:
        return rows[0]
    return {k: [r[k] for r in rows] for k in rows[0]}
