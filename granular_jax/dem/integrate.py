"""Velocity Verlet with rotation, in ``lax.scan`` blocks with a neighbour rebuild per block.

One step (LAMMPS nve/sphere ordering; velocity-dependent forces use half-step velocities):

    v' = v + dt/2 F/m,   w' = w + dt/2 T/I,   r <- r + dt v'   (x wrapped into [0, lx))
    F, T, s <- contact forces(r, v', w', s) + m g (sin theta(t+dt), -cos theta(t+dt))
    v <- v' + dt/2 F/m,  w <- w' + dt/2 T/I

Blocks: every block of ``block_steps`` steps starts with a rebuild of the neighbour tables
(unconditional: under ``vmap`` a ``lax.cond`` rebuild would become a select and rebuild
every step anyway; see benchmarks/bench_dem.py for the measurement). The skin must cover
the motion within a block (:func:`motion_ratio`); a block that outgrew it is reported
``stale`` and the driver redoes the chunk with shorter blocks, and lengthens them again
when the motion leaves room.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from .contact import contact_forces, elastic_energy
from .neighbors import Contacts, rebuild
from .system import Chute, Law, wrap_x


class State(eqx.Module):
    """Dynamic state of one chute (internal units).

    pos, vel: (N, 2); omega: (N,); force: (N, 2) incl. gravity; torque: (N,) at the current
    positions; contacts: tables + history; step: steps since the run began (time = step dt);
    n_sliding: contacts at the Coulomb limit in the last step.
    """

    pos: jnp.ndarray
    vel: jnp.ndarray
    omega: jnp.ndarray
    force: jnp.ndarray
    torque: jnp.ndarray
    contacts: Contacts
    step: jnp.ndarray
    n_sliding: jnp.ndarray


def gravity_vector(theta, dtype):
    """Acceleration g (sin theta, -cos theta) in units of g."""
    return jnp.stack([jnp.sin(theta), -jnp.cos(theta)]).astype(dtype)


def _flat_take(axis_size, in_batched, x, idx, fill):
    """vmap rule of :func:`take_rows` (fill None: clamp) and :func:`take_rows_or_zero` (fill 0:
    zero out of range): one gather of rows from the flattened (B M, ...) batch at idx + b M (XLA's
    batched gather, with operand batching dims, measured 1.8x slower per element on CPU).
    Negative indices count from the end, as in JAX indexing."""
    if not in_batched[0]:
        return (x[idx] if fill is None else jnp.take(x, idx, axis=0, mode="fill", fill_value=fill)), True
    m = x.shape[1]
    if not in_batched[1]:
        idx = jnp.broadcast_to(idx, (axis_size,) + idx.shape)
    off = (jnp.arange(axis_size, dtype=idx.dtype) * m).reshape((axis_size,) + (1,) * (idx.ndim - 1))
    idx = jnp.where(idx < 0, idx + m, idx)
    flat_x = x.reshape((-1,) + x.shape[2:])
    if fill is None:
        return flat_x[jnp.clip(idx, 0, m - 1) + off], True
    flat = jnp.where((idx >= 0) & (idx < m), idx + off, axis_size * m)
    return jnp.take(flat_x, flat, axis=0, mode="fill", fill_value=fill), True


@jax.custom_batching.custom_vmap
def take_rows(x, idx):
    """x[idx] for x (M,) and an int array idx (as JAX indexing: negative from the end, then
    out-of-range clamped); under vmap one flat gather (:func:`_flat_take`; custom_vmap: no
    reverse-mode autodiff, the DEM is not differentiated)."""
    return x[idx]


@jax.custom_batching.custom_vmap
def take_rows_or_zero(x, idx):
    """x[idx] for x (M, ...) (rows), 0 where idx is out of [-M, M) (jnp.take mode "fill");
    batched as :func:`take_rows`."""
    return jnp.take(x, idx, axis=0, mode="fill", fill_value=0)


take_rows.def_vmap(partial(_flat_take, fill=None))
take_rows_or_zero.def_vmap(partial(_flat_take, fill=0))


PACKED_GATHER_MAX_N = 1500
"""Grains (base included) up to which :func:`grain_forces` gathers the partner's share packed (one
gather of (W, N, 3) rows) rather than field by field: the crossover lies between the measured
N = 400 (packed 2x faster) and N = 4000 (field by field 2x faster); not located closer."""


def grain_forces(pos, vel, omega, contacts: Contacts, chute: Chute, law: Law):
    """Grain-grain part: per-grain sums (fx, fz, ft) (N,), new history (W, N) of the half
    table, sliding mask (W, N).

    Each pair is evaluated once, in its owner's row of the slot-major half table (W, N)
    (sums over the leading slot axis vectorise along N); the partner gathers its share
    through the reverse table (force -F, the same f_t: its torque is R_j f_t), so no
    scatter. The fields are gathered one by one (one packed (N, 5) gather measured slower)."""
    n = chute.n
    rad = chute.radius
    h = contacts.hidx
    valid = h < n
    dx = wrap_x(take_rows(pos[:, 0], h) - pos[None, :, 0], chute.lx)
    dz = take_rows(pos[:, 1], h) - pos[None, :, 1]
    dux = take_rows(vel[:, 0], h) - vel[None, :, 0]
    duz = take_rows(vel[:, 1], h) - vel[None, :, 1]
    w_sum = (rad * omega)[None, :] + contacts.hr_j * take_rows(omega, h)
    fx, fz, ft, shear, _, slide = contact_forces(dx, dz, dux, duz, w_sum, contacts.hr_sum, contacts.hm_eff,
                                                 contacts.hshear, valid, law)
    # the partner's share through the reverse table (rev = W N: no partner). Gathered field by
    # field, XLA fuses the contact law into each gather and recomputes it per gathered slot; packed
    # (W, N, 3) and gathered once, it is computed once but gathered as rows. Measured (float32, one
    # core, step): N = 400 packed 48 us against 96 us field by field; N = 4000 packed 521-608 us
    # against 279-315 us. So small systems gather packed (:data:`PACKED_GATHER_MAX_N`).
    if n <= PACKED_GATHER_MAX_N:
        f = jnp.stack([fx, fz, ft], axis=-1)
        own = jnp.sum(f, axis=0).T
        other = jnp.sum(take_rows_or_zero(f.reshape(-1, 3), contacts.rev), axis=0).T
    else:
        own = [jnp.sum(g, axis=0) for g in (fx, fz, ft)]
        other = [jnp.sum(take_rows_or_zero(g.reshape(-1), contacts.rev), axis=0) for g in (fx, fz, ft)]
    return own[0] - other[0], own[1] - other[1], own[2] + other[2], shear, slide


def base_forces(pos, vel, omega, contacts: Contacts, chute: Chute, law: Law):
    """Grain-base part: per-pair (bx, bz, bt) on the mobile grain bi, new history (P,), sliding."""
    n = chute.n
    rad = chute.radius
    bi, bk = contacts.bi, contacts.bk
    bvalid = bi < n
    pb = jnp.concatenate([pos, vel, omega[:, None]], axis=1)[bi]
    rk = pos[bk]
    dxb = wrap_x(rk[:, 0] - pb[:, 0], chute.lx)
    dzb = rk[:, 1] - pb[:, 1]
    rad_i = rad[bi]
    m_b = 1.0 / jnp.where(bvalid, chute.inv_mass[bi], 1.0)
    bx, bz, bt, bshear, _, bslide = contact_forces(dxb, dzb, -pb[:, 2], -pb[:, 3], rad_i * pb[:, 4],
                                                   rad_i + rad[bk], m_b, contacts.bshear, bvalid, law)
    return bx, bz, bt, bshear, bslide


def forces(pos, vel, omega, contacts: Contacts, chute: Chute, law: Law, gvec, count=True, n_before=None):
    """Total force (N, 2), torque (N,), new history (W, N) (half table), (P,) and number of
    sliding contacts: counted when ``count`` (a bool, may be traced), else ``n_before``."""
    rad = chute.radius
    fxs, fzs, fts, shear, slide = grain_forces(pos, vel, omega, contacts, chute, law)
    bx, bz, bt, bshear, bslide = base_forces(pos, vel, omega, contacts, chute, law)
    # grain-base pairs, scatter-added onto the mobile grain (measured against a per-grain
    # reverse table gathered like the grain pairs: the scatter is 20 us a step faster at N = 4000)
    bi = contacts.bi
    fxs = fxs.at[bi].add(bx, mode="drop")
    fzs = fzs.at[bi].add(bz, mode="drop")
    fts = fts.at[bi].add(bt, mode="drop")
    mob = chute.inv_mass > 0
    mass = jnp.where(mob, jnp.pi / 6.0 * (2.0 * rad) ** 3, 0.0)
    f = jnp.stack([fxs + mass * gvec[0], fzs + mass * gvec[1]], axis=1)
    f = jnp.where(mob[:, None], f, 0.0)
    torque = jnp.where(mob, rad * fts, 0.0)

    def n_at_limit():
        return jnp.sum(slide, dtype=jnp.int32) + jnp.sum(bslide, dtype=jnp.int32)

    # the count costs 5 % of a step: a block records only its last step's (lax.cond, not batched)
    n_slide = n_at_limit() if count is True else lax.cond(count, n_at_limit, lambda: n_before)
    return f, torque, shear, bshear, n_slide


def _theta(protocol, step, law, time_unit):
    dt = jnp.asarray(law.dt)
    return protocol.theta((step.astype(dt.dtype) * dt) * time_unit)


def initial_state(pos, vel, omega, contacts: Contacts, chute: Chute, law: Law, protocol, time_unit,
                  step=0) -> State:
    """State with forces evaluated at ``pos`` (history as stored: this evaluation does not
    advance it)."""
    dtype = pos.dtype
    stepa = jnp.asarray(step, jnp.int32)
    g = gravity_vector(_theta(protocol, stepa, law, time_unit), dtype)
    f, t, _, _, ns = forces(pos, vel, omega, contacts, chute, law, g)
    return State(pos, vel, omega, f, t, contacts, stepa, ns)


def verlet_step(state: State, chute: Chute, law: Law, protocol, time_unit, count=True) -> State:
    """One velocity-Verlet step (see module docstring); n_sliding is counted when ``count``
    (a bool, may be traced) and carried over otherwise."""
    dt = law.dt
    im = chute.inv_mass[:, None]
    vh = state.vel + 0.5 * dt * state.force * im
    wh = state.omega + 0.5 * dt * state.torque * chute.inv_inertia
    p = state.pos + dt * vh
    x = p[:, 0]  # wrapped once into [0, lx) (a step moves far less than lx): jnp.mod's fmod is a
    x = jnp.where(x < 0, x + chute.lx, jnp.where(x >= chute.lx, x - chute.lx, x))  # serial libm call
    pos = jnp.stack([x, p[:, 1]], axis=1)
    step = state.step + 1
    g = gravity_vector(_theta(protocol, step, law, time_unit), pos.dtype)
    # materialised once: fused into the force kernel's gathers, the half-step updates would be
    # recomputed for every slot of every field (measured: +120 us a step at N = 4000)
    pos, vh, wh = lax.optimization_barrier((pos, vh, wh))
    f, t, shear, bshear, ns = forces(pos, vh, wh, state.contacts, chute, law, g, count, state.n_sliding)
    vel = vh + 0.5 * dt * f * im
    omega = wh + 0.5 * dt * t * chute.inv_inertia
    contacts = eqx.tree_at(lambda c: (c.hshear, c.bshear), state.contacts, (shear, bshear))
    return State(pos, vel, omega, f, t, contacts, step, ns)


def motion_ratio(pos, ref_pos, chute: Chute, skin: float):
    """How much of the skin the motion since the last rebuild used (> 1: tables stale).

    Grain-grain: a pair missing from the half table was >= R_i + R_j + skin apart at the
    rebuild, so it can touch only once |d_i - d_j| > skin (d: displacements since the rebuild).
    Three bounds on |d_i - d_j|, the smallest is used:
    - one common shift s (the mid-range of the mobile displacements, which in a shear flow
      halves the bound of the usual s = 0): |d_i - d_j| <= 2 max_i |d_i - s|;
    - an affine field s(z) = a + b z of the rebuild heights (least squares over the mobile
      grains; the shear of a chute flow): with e = max_i |d_i - s(z_i)|,
      |d_i - d_j| <= |b| |z_i - z_j| + 2 e, and a touching pair has |z_i - z_j| < 2 R_max +
      |d_i - d_j| at the rebuild, so |d_i - d_j| <= 2 (|b| R_max + e) / (1 - |b|). In a
      steady chute flow this is 2.2x below the first (benchmarks/bench_dem.py, h = 20 d), so
      the tables last twice as many steps. Any (a, b) gives a valid bound: the fit only
      makes it tight.
    - a cubic field s(z) of the rebuild heights (least squares, per component): any field with
      |s'| <= L over the mobile grains' rebuild heights gives |d_i - d_j| <= 2 (L R_max + e) /
      (1 - L) the same way, e = max_i |d_i - s(z_i)|. A Bagnold profile's displacement,
      1 - (1 - z/h)^{3/2}, leaves an affine residual of 0.081 of the top's displacement and a
      cubic one of 0.0045 (L 1.46 against 1.03 of the top's over h). Measured at h = 110 d,
      9 m/s, with the base bound below: blocks of 80 steps instead of 50, the grains' velocity
      fluctuations (e = 0.08 d after 80 steps) now the limit.
    Grain-base (reach R_i + R_k + skin, base fixed): a pair missing from the table needs
    |d_i| > skin; and a base grain k lies below the base top (z_k + R_k <= top), so grain i
    touches it only once z_i0 + d_z < top + R_i: |d_i| > z_i0 - top - R_i. Each grain may move
    lim_i = max(skin, z_i0 - top - R_i). Returns max(min(the three grain-grain bounds) /
    (skin/2), max_i |d_i| / lim_i) over mobile grains.
    """
    mob = chute.inv_mass > 0
    d = pos - ref_pos
    dx = wrap_x(d[:, 0], chute.lx)
    dz = d[:, 1]

    def mid(v):
        return 0.5 * (jnp.max(jnp.where(mob, v, -jnp.inf)) + jnp.min(jnp.where(mob, v, jnp.inf)))

    sx, sz = mid(dx), mid(dz)
    rel = jnp.sqrt(jnp.max(jnp.where(mob, (dx - sx) ** 2 + (dz - sz) ** 2, 0.0)))
    r_max = jnp.max(jnp.where(mob, chute.radius, 0.0))
    # affine field: least squares of (dx, dz) on the rebuild height z0 over the mobile grains
    z0 = ref_pos[:, 1]
    w = mob.astype(pos.dtype)
    zm = jnp.sum(w * z0) / jnp.maximum(jnp.sum(w), 1.0)
    zc = jnp.where(mob, z0 - zm, 0.0)
    var = jnp.sum(zc * zc)
    safe = jnp.where(var > 0, var, 1.0)
    bx, bz = jnp.sum(zc * dx) / safe, jnp.sum(zc * dz) / safe
    ax, az = mid(dx - bx * zc), mid(dz - bz * zc)  # mid-range of the residual: the least max
    e = jnp.sqrt(jnp.max(jnp.where(mob, (dx - ax - bx * zc) ** 2 + (dz - az - bz * zc) ** 2, 0.0)))
    b = jnp.sqrt(bx * bx + bz * bz)
    aff = jnp.where(b < 0.5, (b * r_max + e) / (1.0 - jnp.minimum(b, 0.5)), jnp.inf)
    lip3, e3 = _cubic_field(z0, dx, dz, w, mid)
    cub = jnp.where(lip3 < 0.5, (lip3 * r_max + e3) / (1.0 - jnp.minimum(lip3, 0.5)), jnp.inf)
    grain = jnp.minimum(rel, jnp.minimum(aff, cub)) / (0.5 * skin)
    base_top = jnp.max(jnp.where(mob, -jnp.inf, ref_pos[:, 1] + chute.radius))
    lim = jnp.maximum(skin, ref_pos[:, 1] - base_top - chute.radius)
    absr = jnp.max(jnp.where(mob, (dx * dx + dz * dz) / (lim * lim), 0.0))
    return jnp.maximum(grain, jnp.sqrt(absr))


def _cubic_field(z0, dx, dz, w, mid):
    """(L, e) of the least-squares cubic s(z) = (s_x, s_z)(z) of the displacements (dx, dz) on the
    rebuild heights z0 over the grains of weight w = 1 (0: left out): L = sqrt(max|s_x'|^2 +
    max|s_z'|^2) over [min z0, max z0] of those grains (>= max |s'|), e = max |d - s(z0)| with each
    component's residual centred on its mid-range (``mid``). In z scaled to [-1, 1] (conditioning)."""
    on = w > 0
    lo = jnp.min(jnp.where(on, z0, jnp.inf))
    hi = jnp.max(jnp.where(on, z0, -jnp.inf))
    half = jnp.maximum(0.5 * (hi - lo), 1e-6)
    t = jnp.where(on, (z0 - 0.5 * (lo + hi)) / half, 0.0)
    basis = jnp.stack([jnp.ones_like(t), t, t * t, t * t * t], axis=1)  # (N, 4)
    x = basis * w[:, None]
    gram = x.T @ x + 1e-9 * jnp.eye(4, dtype=t.dtype)
    coef = jnp.linalg.solve(gram, x.T @ jnp.stack([dx * w, dz * w], axis=1))  # (4, 2)

    def max_slope(c):  # max |s'(t)| / half on [-1, 1]: s' = c1 + 2 c2 t + 3 c3 t^2
        q = lambda tt: c[1] + 2.0 * c[2] * tt + 3.0 * c[3] * tt * tt  # noqa: E731
        vertex = jnp.clip(-c[2] / jnp.where(c[3] != 0, 3.0 * c[3], 1.0), -1.0, 1.0)
        return jnp.maximum(jnp.maximum(jnp.abs(q(-1.0)), jnp.abs(q(1.0))), jnp.abs(q(vertex))) / half

    lip = jnp.sqrt(max_slope(coef[:, 0]) ** 2 + max_slope(coef[:, 1]) ** 2)
    rx, rz = dx - basis @ coef[:, 0], dz - basis @ coef[:, 1]
    rx, rz = rx - mid(rx), rz - mid(rz)
    e = jnp.sqrt(jnp.max(jnp.where(on, rx * rx + rz * rz, 0.0)))
    return lip, e


def _rebuild_state(state: State, chute: Chute, skin: float) -> State:
    return eqx.tree_at(lambda s: s.contacts, state, rebuild(state.contacts, state.pos, chute, skin))


def run_blocks(state: State, chute: Chute, law: Law, protocol, time_unit, observe, *, n_blocks: int,
               block_steps: int, skin: float, schedule: str = "fixed"):
    """Advance ``n_blocks * block_steps`` steps. Single system (vmap it for a batch).

    observe(state, chute) -> pytree of per-block observables (recorded after every block).
    schedule "fixed": rebuild at the start of each block; "cond": rebuild inside the step
    whenever :func:`motion_ratio` exceeds 1 (jax-md's criterion, sharpened), for comparison.
    Returns (state, series, flags) with flags = dict(overflow, stale, motion, nonfinite,
    escaped); ``motion`` is the largest motion ratio of any block (stale: > 1).
    ``block_steps`` may be traced (a ``fori_loop`` bound): the jitted versions below take it
    as a dynamic argument, so halving it after a stale block does not recompile.
    """
    def step_fixed(st, i):
        return verlet_step(st, chute, law, protocol, time_unit, i == block_steps - 1), None

    def step_cond(st, _):
        need = motion_ratio(st.pos, st.contacts.ref_pos, chute, skin) > 1.0
        st = lax.cond(need, lambda s: _rebuild_state(s, chute, skin), lambda s: s, st)
        return verlet_step(st, chute, law, protocol, time_unit), None

    def block(carry, _):
        st, motion = carry
        if schedule == "fixed":
            st = _rebuild_state(st, chute, skin)
            st = lax.fori_loop(0, block_steps, lambda i, s: step_fixed(s, i)[0], st)
        else:
            st = lax.fori_loop(0, block_steps, lambda i, s: step_cond(s, i)[0], st)
        motion = jnp.maximum(motion, motion_ratio(st.pos, st.contacts.ref_pos, chute, skin))
        return (st, motion), observe(st, chute)

    (state, motion), series = lax.scan(block, (state, jnp.zeros((), state.pos.dtype)), None, length=n_blocks)
    mob = chute.inv_mass > 0
    z = state.pos[:, 1]
    flags = dict(
        overflow=state.contacts.overflow,
        stale=motion > 1.0,
        motion=motion,
        nonfinite=~jnp.all(jnp.isfinite(state.pos)) | ~jnp.all(jnp.isfinite(state.vel)),
        escaped=jnp.any(mob & ((z < 0.0) | (z > chute.lz - 3.0))),
    )
    return state, series, flags


def energy(state: State, chute: Chute, law: Law, theta):
    """Total mechanical energy [rho d^4 g]: kinetic (translation + rotation), gravitational
    (-m g.r, z from 0, x included only through the tilt) and elastic springs."""
    mob = chute.inv_mass > 0
    m = jnp.where(mob, jnp.pi / 6 * (2 * chute.radius) ** 3, 0.0)
    inertia = m * (2 * chute.radius) ** 2 / 10
    ke = 0.5 * jnp.sum(m[:, None] * state.vel**2) + 0.5 * jnp.sum(inertia * state.omega**2)
    g = gravity_vector(theta, state.pos.dtype)
    pe = -jnp.sum(m * (g[0] * state.pos[:, 0] + g[1] * state.pos[:, 1]))
    c = state.contacts
    n = chute.n
    pj = state.pos[c.nbrs.idx]
    dx = wrap_x(pj[..., 0] - state.pos[:, 0:1], chute.lx)
    dz = pj[..., 1] - state.pos[:, 1:2]
    ee = 0.5 * jnp.sum(elastic_energy(dx, dz, c.r_sum, c.shear, c.nbrs.idx < n, law))
    pb, pk = state.pos[c.bi], state.pos[c.bk]
    eb = jnp.sum(elastic_energy(wrap_x(pk[:, 0] - pb[:, 0], chute.lx), pk[:, 1] - pb[:, 1],
                                chute.radius[c.bi] + chute.radius[c.bk], c.bshear, c.bi < n, law))
    return ke + pe + ee + eb


run_blocks_jit = jax.jit(run_blocks, static_argnames=("observe", "n_blocks", "skin", "schedule"))
initial_state_jit = jax.jit(initial_state, static_argnames=("time_unit",))


def _vmapped_blocks(state, chute, law, protocol, time_unit, block_steps, *, observe, n_blocks, skin, schedule):
    f = partial(run_blocks, observe=observe, n_blocks=n_blocks, block_steps=block_steps, skin=skin,
                schedule=schedule)
    return jax.vmap(f, in_axes=(0, 0, 0, 0, None))(state, chute, law, protocol, time_unit)


@partial(jax.jit, static_argnames=("observe", "n_blocks", "skin", "schedule"))
def _run_blocks_batch_jit(state, chute, law, protocol, time_unit, observe, *, n_blocks, block_steps, skin,
                          schedule="fixed"):
    return _vmapped_blocks(state, chute, law, protocol, time_unit, block_steps, observe=observe, n_blocks=n_blocks,
                           skin=skin, schedule=schedule)


_SHARDED: dict = {}


def run_blocks_batch(state, chute, law, protocol, time_unit, observe, *, n_blocks, block_steps, skin,
                     schedule="fixed"):
    """:func:`run_blocks` vmapped over a leading batch axis of state, chute, law and protocol.

    A batch spread member-wise over several devices (:func:`granular_jax.dem.sim.over_devices`)
    runs as one ``shard_map``: each device steps its own members. Under a plain jit the batched
    gathers (``take_rows``: one gather from the flattened members) index across the devices'
    shards, and XLA all-gathered positions and forces over the devices at every step (six
    all-gathers in the step's loop body of the compiled HLO)."""
    sh = getattr(state.pos, "sharding", None)
    mesh = getattr(sh, "mesh", None)
    if mesh is None or mesh.size < 2:
        return _run_blocks_batch_jit(state, chute, law, protocol, time_unit, observe, n_blocks=n_blocks,
                                     block_steps=block_steps, skin=skin, schedule=schedule)
    fn = sharded_blocks(mesh, observe, n_blocks, skin, schedule)
    return fn(state, chute, law, protocol, jnp.asarray(time_unit, state.pos.dtype), jnp.asarray(block_steps))


def sharded_blocks(mesh, observe, n_blocks: int, skin: float, schedule: str = "fixed"):
    """The jitted ``shard_map`` chunk of :func:`run_blocks_batch` over ``mesh`` (members split on
    its first axis), called as fn(state, chute, law, protocol, time_unit, block_steps); cached by
    value (a Mesh of the same devices is the same key, so a new Sim does not recompile)."""
    key = (mesh, observe, int(n_blocks), float(skin), schedule)
    fn = _SHARDED.get(key)
    if fn is None:
        spec = jax.sharding.PartitionSpec(mesh.axis_names[0])
        local = partial(_vmapped_blocks, observe=observe, n_blocks=n_blocks, skin=skin, schedule=schedule)
        rep = jax.sharding.PartitionSpec()
        fn = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(spec, spec, spec, spec, rep, rep), out_specs=spec,
                                   check_vma=False))
        _SHARDED[key] = fn
    return fn
