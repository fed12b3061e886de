"""Neighbour tables and contact history that survives rebuilds.

Two tables, both rebuilt together at the start of every block of steps:

- grain-grain: ``jax_md.partition.neighbor_list`` in Dense format, a full table (row i lists
  every mobile j within r_cut = 2 R_max + skin, R_max rounded up (:func:`grain_cutoff`), so
  forces are row sums: no scatter). The box given to jax-md is periodic in both directions
  but tall (``Chute.lz``); our metric is periodic in x only, so pairs that the cell list finds
  across the z wrap are rejected by distance, and the driver asserts that no grain ever gets
  near z = lz.
- grain-base: the base is fixed and evenly spaced in x (pitch p = lx / n_base), so the base
  grains a mobile grain can touch are found arithmetically; the pairs within reach
  (R_i + R_k + skin) are compacted into a short sparse list (i, k) of static capacity.

- half table (what the force kernel reads): after each jax-md build, the pairs within reach
  of each other (|r_ij| < R_i + R_j + skin, the same motion bound as the cutoff covers) are
  compacted into a slot-major table ``hidx`` (W, N) holding every pair once, in the row of
  its owner (i < j owns (i, j) when i + j is odd, j owns it when even: balanced rows whatever
  the numbering); ``rev`` (W, N) lists for every grain the flat half slots (q N + owner) whose
  partner it is, so that it gathers its share (-F, the same f_t) instead of a scatter. One
  spring per contact (``hshear``), as in LAMMPS. The work of the force kernel is linear in
  W, which must hold the fullest row of either table: ownership starts from the parity rule
  and is then balanced (:func:`half_tables`: pairs move from grains that own more than they
  are partner of to grains that own fewer), so that W is about half the most near pairs of
  any grain rather than the binomial tail of a coin toss per pair; W is a capacity of its
  own, grown to what a rebuild needed when it overflows (:func:`grown_capacities`).

History (the tangential spring s of eq A5) is stored per slot and carried to the new table
by matching the pair (i, j), never the slot position. The stored layout (``Contacts.shear``,
what packings and checkpoints keep) is that of the jax-md table ``nbrs.idx`` (N, K), both
copies of a pair holding its spring. A list that would need more slots
than allocated sets ``overflow``; the driver then reallocates and redoes the chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import math
import sys
import types
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .system import Chute, wrap_x

if TYPE_CHECKING:
    from jax_md import partition


def _partition():
    """``jax_md.partition``, imported on first use and alone: jax-md's package ``__init__`` imports
    every module, its neural networks (e3nn) and rigid-body shapes included (12 s of a 22 s
    ``dem run`` start-up, measured), of which the neighbour lists need none. So where jax-md is not
    imported yet, its package is stood in for by a bare module with the package's path while
    ``partition`` and what it imports (space, util, dataclasses) load, then removed: a later
    ``import jax_md`` runs the real ``__init__`` and finds these submodules loaded."""
    name = "jax_md.partition"
    if name in sys.modules:
        return sys.modules[name]
    stub = None
    if "jax_md" not in sys.modules:
        spec = importlib.util.find_spec("jax_md")
        stub = types.ModuleType("jax_md")
        stub.__path__ = list(spec.submodule_search_locations)
        sys.modules["jax_md"] = stub
    try:
        with jax.numpy_dtype_promotion("standard"):
            return importlib.import_module(name)
    finally:
        if stub is not None and sys.modules.get("jax_md") is stub:
            del sys.modules["jax_md"]


CUTOFF_GRID = 20  # per d: R_max is rounded up to a multiple of 1/CUTOFF_GRID d in the cutoff


def grain_cutoff(chute_or_rmax, skin: float) -> float:
    """r_cut = 2 R + skin [d], R the largest mobile radius rounded up to a multiple of 0.05 d
    (1 / ``CUTOFF_GRID``): packings of one size law, whose largest grains differ by seed
    (0.589-0.5999 d for +-20 %), then share the cutoff, hence the jax-md functions and every
    compiled chunk (the cutoff is a static field of the neighbour list). A wider cutoff only
    adds far candidates, which the half table drops (reach R_i + R_j + skin)."""
    rmax = float(jnp.max(chute_or_rmax.radius[..., chute_or_rmax.n_base:])) if isinstance(
        chute_or_rmax, Chute) else float(chute_or_rmax)
    rmax = math.ceil(rmax * CUTOFF_GRID - 1e-6) / CUTOFF_GRID
    return 2.0 * rmax + float(skin)


@functools.lru_cache(maxsize=64)
def grain_neighbor_fns(lx: float, lz: float, n_base: int, r_cut: float, capacity_multiplier: float = 1.25):
    """jax-md neighbour-list functions for mobile-mobile pairs (base rows and columns masked)."""
    def distance(ra, rb, **unused):  # x periodic (minimum image), z not; a metric, not a displacement:
        d = ra - rb  # no (..., 2) vector stacked, then summed (jax-md's update 5.2 -> 4.2 ms at N = 4000)
        dx = wrap_x(d[..., 0], lx)
        return jnp.sqrt(dx * dx + d[..., 1] * d[..., 1])

    def mask_base(idx):
        n = idx.shape[0]
        row = jnp.arange(n)[:, None]
        return jnp.where((row < n_base) | (idx < n_base), n, idx)

    partition = _partition()
    # the cutoff 2^-20 wider: sqrt then square may round a pair at r_cut (two grains of R_max
    # exactly skin apart, the widest reach of half_tables) out of the table
    return partition.neighbor_list(
        distance, jnp.array([lx, lz]), r_cut * (1.0 + 2.0**-20), dr_threshold=0.0,
        capacity_multiplier=capacity_multiplier, format=partition.NeighborListFormat.Dense,
        custom_mask_function=mask_base)


def _jax_md(fn, *args):
    """Call a jax-md neighbour-list function under standard dtype promotion: jax-md casts
    the box to float32 (``f32(box)`` in jax_md/partition.py) and mixes it with the
    positions' dtype, which strict promotion (``jax_numpy_dtype_promotion="strict"``)
    rejects. The values are those of standard promotion either way."""
    with jax.numpy_dtype_promotion("standard"):
        return fn(*args)


class History(eqx.Module):
    """Stored contact history (what a packing file or checkpoint keeps): the tables' index
    arrays and springs, to be pair-matched onto freshly built tables."""

    idx: jnp.ndarray
    shear: jnp.ndarray
    bi: jnp.ndarray
    bk: jnp.ndarray
    bshear: jnp.ndarray


class Contacts(eqx.Module):
    """Neighbour tables with their history.

    nbrs: jax-md NeighborList, idx (N, K), pad value N (the full table);
    r_sum, m_eff, r_j: (N, K) full-table slot constants (R_i + R_j, 1/(1/m_i+1/m_j), R_j);
    hidx: (W, N) half table, pad N; hshear: (W, N) its springs; hr_sum, hm_eff, hr_j: (W, N)
    its slot constants; rev: (W, N) flat half slots (q N + i) where the grain is the partner,
    pad W N; full_slot: (N, K) flat half slot of each full slot (pad W N), so that
    ``shear`` (N, K) is the history in the full layout;
    bi, bk: (P,) base pairs (mobile i, base k), pad N; bshear: (P,); ref_pos: (N, 2)
    positions at the last rebuild; overflow: sticky flag; base_need: the most base pairs any
    rebuild found (int32, running max), half_need: the most half or reverse slots any row
    needed (running max, the W it needs), so that an overflow grows only
    what is needed (jax-md's error code says which of its buffers overflowed: see
    :func:`grown_capacities`).
    """

    nbrs: partition.NeighborList
    r_sum: jnp.ndarray
    m_eff: jnp.ndarray
    r_j: jnp.ndarray
    hidx: jnp.ndarray
    hshear: jnp.ndarray
    hr_sum: jnp.ndarray
    hm_eff: jnp.ndarray
    hr_j: jnp.ndarray
    rev: jnp.ndarray
    full_slot: jnp.ndarray
    bi: jnp.ndarray
    bk: jnp.ndarray
    bshear: jnp.ndarray
    ref_pos: jnp.ndarray
    overflow: jnp.ndarray
    base_need: jnp.ndarray
    half_need: jnp.ndarray

    @property
    def shear(self):
        """History in the layout of ``nbrs.idx`` (N, K): both slots of a pair hold its spring."""
        flat = jnp.concatenate([self.hshear.reshape(self.hshear.shape[:-2] + (-1,)),
                                jnp.zeros(self.hshear.shape[:-2] + (1,), self.hshear.dtype)], axis=-1)
        if flat.ndim == 1:
            return flat[self.full_slot]
        return jax.vmap(lambda f, s: f[s])(flat.reshape(-1, flat.shape[-1]),
                                            self.full_slot.reshape((-1,) + self.full_slot.shape[-2:])
                                            ).reshape(self.full_slot.shape)

    @property
    def capacity(self) -> tuple[int, int]:
        return int(self.nbrs.idx.shape[-1]), int(self.bi.shape[-1])


BALANCE_ROUNDS = 2  # rounds of ownership balancing in half_tables


def half_tables(chute: Chute, idx, pos, skin: float, width: int):
    """Half table of a full Dense table ``idx`` (N, K) at ``pos`` (see the module docstring).

    Ownership of a near pair (|r_ij| < R_i + R_j + skin): the parity rule (i < j owns when
    i + j is odd, j when even), then balanced towards T = ceil(max_i near_i / 2), the least
    W any ownership can have: in each of ``BALANCE_ROUNDS`` rounds a grain owning o > T
    pairs gives up to o - T of them to partners owning fewer than T (each takes up to T
    minus what it owns), then a grain partner of p > T pairs takes up to p - T of them from
    owners partner of fewer than T (each gives up to T minus that). Both rows of a pair
    decide from the same numbers (the twin slot's), so each pair keeps exactly one owner.

    Returns (hidx (W, N), rev (W, N), full_slot (N, K), need): need is the most half or
    reverse slots any row needs (> W: overflow)."""
    n, k = idx.shape
    rad = chute.radius
    i = jnp.arange(n, dtype=idx.dtype)[:, None]
    real = idx < n
    jj = jnp.where(real, idx, 0)
    d = pos[jj] - pos[:, None, :]
    dx = wrap_x(d[..., 0], chute.lx)
    reach = rad[:, None] + rad[jj] + skin
    near = real & (dx * dx + d[..., 1] ** 2 < reach * reach)  # symmetric, bit for bit
    # twin: the slot of row j = idx[i, s] that holds i, as a flat index j K + s'
    twin = (jj * k + jnp.argmax(idx[jj] == i[:, :, None], axis=2).astype(idx.dtype)).reshape(-1)

    def at_twin(a):  # (N, K) -> the value of each slot's twin
        return a.reshape(-1)[twin].reshape(n, k)

    def first(mask, count):  # the first `count` (per row, (N, 1)) slots of mask
        return mask & (jnp.cumsum(mask, axis=1, dtype=idx.dtype) <= count)

    own = near & ((((i + idx) % 2) == 1) == (i < idx))
    t = (jnp.max(jnp.sum(near, axis=1, dtype=idx.dtype)) + 1) // 2
    for _ in range(BALANCE_ROUNDS):
        o = jnp.sum(own, axis=1, dtype=idx.dtype)  # owned, (N,)
        # givers: o > T offer to partners owning < T; each partner takes at most T - o_j
        offer = first(own & (o[:, None] > t) & (o[jj] < t), o[:, None] - t)
        take = first(near & ~own & at_twin(offer), t - o[:, None])
        own = (own & ~at_twin(take)) | take
        p = jnp.sum(near & ~own, axis=1, dtype=idx.dtype)  # partnered, (N,)
        # takers: p > T ask the owners partnered in < T; each owner gives at most T - p_i
        ask = first(near & ~own & (p[:, None] > t) & (p[jj] < t), p[:, None] - t)
        give = first(own & at_twin(ask), t - p[:, None])
        own = (own & ~give) | (near & at_twin(give))
    rank = jnp.cumsum(own, axis=1, dtype=idx.dtype) - 1  # slot of an owned pair in its owner's half row
    q = jnp.arange(width, dtype=idx.dtype)
    hit = own[None, :, :] & (rank[None, :, :] == q[:, None, None])  # (W, N, K)
    hidx = jnp.where(jnp.any(hit, axis=2), jnp.sum(jnp.where(hit, idx[None], 0), axis=2), n).astype(idx.dtype)
    pad = width * n
    other = near & ~own  # owned by the partner j: its slot is q N + j, q its rank in row j
    q_other = at_twin(rank)
    slot_own = jnp.where(rank < width, rank * n + i, pad)
    slot_other = jnp.where(q_other < width, q_other * n + jj, pad)
    full_slot = jnp.where(own, slot_own, jnp.where(other, slot_other, pad)).astype(idx.dtype)
    rrank = jnp.cumsum(other, axis=1, dtype=idx.dtype) - 1
    rhit = other[None, :, :] & (rrank[None, :, :] == q[:, None, None])
    rev = jnp.where(jnp.any(rhit, axis=2), jnp.sum(jnp.where(rhit, full_slot[None], 0), axis=2), pad)
    need = jnp.maximum(jnp.max(jnp.sum(own, axis=1)), jnp.max(jnp.sum(other, axis=1)))
    return hidx, rev.astype(idx.dtype), full_slot, need.astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("skin",))
def _half_need_jit(chute, idx, pos, skin):
    """The half width W that ``pos`` needs."""
    return half_tables(chute, idx, pos, skin, 1)[3]


def _assemble(chute: Chute, nbrs, old_idx, old_shear, pos, skin, width, bi, bk, bshear, overflow, base_need,
              half_need):
    """Contacts of half width ``width`` from a fresh jax-md table, the springs carried by pair
    from an old full-layout table (old_idx, old_shear: (N, K_old); None: no history)."""
    hidx, rev, full_slot, need = half_tables(chute, nbrs.idx, pos, skin, width)
    if old_idx is None:
        hshear = jnp.zeros(hidx.shape, pos.dtype)
    else:  # straight onto the half rows: (N, K_old, W) comparisons, not (N, K_old, K) then (N, K, W)
        hshear = match_dense(old_idx, old_shear, hidx.T).T
    r_sum, m_eff, r_j = slot_constants(chute, nbrs.idx)
    hr_sum, hm_eff, hr_j = (a.T for a in slot_constants(chute, hidx.T))
    return Contacts(nbrs, r_sum, m_eff, r_j, hidx, hshear, hr_sum, hm_eff, hr_j, rev, full_slot, bi, bk, bshear,
                    pos, overflow | (need > width), base_need, jnp.maximum(half_need, need))


def match_dense(old_idx, old_shear, new_idx):
    """History of row i, slot k' of the new table = that of the old slot holding the same j.

    old_idx, new_idx: (N, K_old), (N, K_new) int; old_shear: (N, K_old). O(N K_old K_new).
    """
    n = old_idx.shape[0]
    same = (old_idx[:, :, None] == new_idx[:, None, :]) & (new_idx[:, None, :] < n)
    return jnp.sum(jnp.where(same, old_shear[:, :, None], 0.0), axis=1)


def _pair_key(i, k, n):
    key_dtype = jnp.int64 if jax.config.jax_enable_x64 else jnp.int32
    return i.astype(key_dtype) * (n + 1) + k.astype(key_dtype)


def match_sparse(old_i, old_k, old_s, new_i, new_k, n: int):
    """Sparse-list analogue of :func:`match_dense`: sort old keys (i, k), binary-search new ones."""
    old_key = _pair_key(old_i, old_k, n)
    order = jnp.argsort(old_key)
    sorted_key = old_key[order]
    new_key = _pair_key(new_i, new_k, n)
    pos = jnp.clip(jnp.searchsorted(sorted_key, new_key), 0, old_key.shape[0] - 1)
    hit = (sorted_key[pos] == new_key) & (new_i < n)
    return jnp.where(hit, old_s[order][pos], 0.0)


def _base_window(chute: Chute, skin: float) -> int:
    pitch = chute.lx / chute.n_base
    reach = 0.6 * 1.0 + 1.5 + skin  # max mobile radius (0.6 d) + max base radius (1.5 d)
    return int(math.ceil(2 * reach / pitch)) + 2


def base_candidates(pos, chute: Chute, skin: float, capacity: int):
    """(bi, bk, count): pairs (mobile i: inv_mass > 0, base k) with |r_k - r_i| < R_i + R_k + skin, compacted
    into ``capacity`` slots (pad N); count > capacity means overflow."""
    n, nb = chute.n, chute.n_base
    if nb == 0:  # no base (unit tests of the contact law)
        return jnp.full((capacity,), n, jnp.int32), jnp.full((capacity,), n, jnp.int32), jnp.zeros((), jnp.int32)
    pitch = chute.lx / nb
    w = _base_window(chute, skin)
    x = pos[:, 0]
    k0 = jnp.floor(x / pitch - 0.5).astype(jnp.int32) - (w // 2 - 1)
    ks = jnp.mod(k0[:, None] + jnp.arange(w, dtype=jnp.int32)[None, :], nb)  # (N, w) base indices
    d = pos[ks] - pos[:, None, :]
    dx = wrap_x(d[..., 0], chute.lx)
    reach = chute.radius[:, None] + chute.radius[ks] + skin
    ok = (dx * dx + d[..., 1] ** 2 < reach**2) & (chute.inv_mass > 0)[:, None]  # mobile (not base, wall, parked)
    ok = ok.reshape(-1)
    rows = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], ks.shape).reshape(-1)
    cols = ks.reshape(-1).astype(jnp.int32)
    count = jnp.sum(ok)
    slot = jnp.where(ok, jnp.cumsum(ok) - 1, capacity)
    bi = jnp.full((capacity + 1,), n, jnp.int32).at[slot].set(jnp.where(ok, rows, n), mode="drop")[:capacity]
    bk = jnp.full((capacity + 1,), n, jnp.int32).at[slot].set(jnp.where(ok, cols, n), mode="drop")[:capacity]
    return bi, bk, count


def slot_constants(chute: Chute, idx):
    """(r_sum, m_eff, r_j) of every slot of a Dense table idx (N, K)."""
    n = chute.n
    rad = jnp.concatenate([chute.radius, jnp.zeros((1,), chute.radius.dtype)])
    im = jnp.concatenate([chute.inv_mass, jnp.ones((1,), chute.inv_mass.dtype)])
    r_j = rad[idx]
    r_sum = chute.radius[:, None] + r_j
    isum = chute.inv_mass[:, None] + im[idx]
    m_eff = jnp.where(idx < n, 1.0 / jnp.where(isum > 0, isum, 1.0), 0.0)
    return r_sum, m_eff, r_j


def rebuild(contacts: Contacts, pos, chute: Chute, skin: float) -> Contacts:
    """Rebuild both tables at ``pos`` keeping capacities, carry history by pair (jit-able)."""
    nbrs = _jax_md(contacts.nbrs.update, pos)
    bi, bk, count = base_candidates(pos, chute, skin, contacts.bi.shape[0])
    bshear = match_sparse(contacts.bi, contacts.bk, contacts.bshear, bi, bk, chute.n)
    overflow = contacts.overflow | (nbrs.did_buffer_overflow != 0) | (count > contacts.bi.shape[0])
    need = jnp.maximum(contacts.base_need, count.astype(jnp.int32))
    return _assemble(chute, nbrs, contacts.nbrs.idx, contacts.shear, pos, skin, contacts.hidx.shape[-2], bi, bk,
                     bshear, overflow, need, contacts.half_need)


_CELL_FNS: dict = {}
_BUILD_FNS: dict = {}


def allocate(pos, chute: Chute, skin: float, capacity_multiplier: float = 1.25, old: Contacts | None = None,
             min_capacity: tuple[int, ...] | None = None, exact: bool = False, check: bool = True,
             fit: bool = False):
    """Allocate tables for ``pos`` (N, 2) or a batch (B, N, 2) (Python, not jit-able).

    Capacities: the max over the batch of the occupancy found now, times capacity_multiplier
    (the half width W: what the fullest row needs now), and at least
    ``min_capacity`` = (K, P, cell capacity, W) when given (used to resume exactly; a 3-tuple,
    from before W was a capacity, leaves W to the need). ``fit``: min_capacity as they are
    when they hold ``pos`` (no table overflows), else as above (a packing loaded with the
    capacities of the run that made it: the same shapes, its compiled chunk). History is
    carried over from ``old`` by pair matching.
    Returns (contacts, fns): fns are the jax-md functions (static).
    """
    batched = pos.ndim == 3
    posb = pos if batched else pos[None]
    cb = chute if batched else jax.tree_util.tree_map(lambda a: a[None], chute)
    r_cut = grain_cutoff(float(jnp.max(cb.radius[:, chute.n_base:])), skin)
    fns = grain_neighbor_fns(chute.lx, chute.lz, chute.n_base, r_cut, capacity_multiplier)
    first = _jax_md(fns.allocate, posb[0])
    # jax-md makes a new cell-list closure per allocation; reuse one so that shapes, not
    # function identities, decide when a jitted chunk is retraced.
    cl_fn = _CELL_FNS.setdefault(id(fns), first.cell_list_fn)
    dtype = pos.dtype

    def make(k, p, c, w):
        template = dataclasses.replace(first, max_occupancy=int(k), cell_list_capacity=int(c), cell_list_fn=cl_fn)

        def build(p_, ch, old_c):
            nbrs = _jax_md(template.update, p_)
            bi, bk, cnt = base_candidates(p_, ch, skin, p)
            if old_c is None:
                old_idx = old_shear = None
                bshear = jnp.zeros(bi.shape, dtype)
            else:
                old_idx = old_c.nbrs.idx if isinstance(old_c, Contacts) else old_c.idx
                old_shear = old_c.shear
                bshear = match_sparse(old_c.bi, old_c.bk, old_c.bshear, bi, bk, ch.n)
            ovf = (nbrs.did_buffer_overflow != 0) | (cnt > p)
            return _assemble(ch, nbrs, old_idx, old_shear, p_, skin, w, bi, bk, bshear, ovf, cnt.astype(jnp.int32),
                             jnp.zeros((), jnp.int32))

        # jitted (one compile per shape, not hundreds of eager op compiles); the template's
        # static fields (capacities, cell-list function) are closed over, cached by key
        # the dtype too: ``build`` closes over it (a fresh table's base springs are zeros of it),
        # so a float32 run's build reused by a float64 one would mix the two (issue 29)
        key = (id(fns), int(k), int(c), int(p), int(w), float(skin), batched, old is None,
               None if old is None else type(old).__name__, jnp.dtype(dtype).name)
        run = _BUILD_FNS.get(key)
        if run is None:
            if batched:
                run = jax.jit(jax.vmap(lambda p_, ch: build(p_, ch, None)) if old is None else jax.vmap(build))
            else:
                run = jax.jit((lambda p_, ch: build(p_, ch, None)) if old is None else build)
            _BUILD_FNS[key] = run
        return run(pos, chute) if old is None else run(pos, chute, old)

    if fit and min_capacity is not None and len(min_capacity) == 4:
        out = make(*(int(x) for x in min_capacity))
        if not bool(jnp.any(out.overflow)):
            return out, fns
    occ, cells, bcount, half = [], [], [], []
    for b in range(posb.shape[0]):
        nb_ = first if b == 0 else _jax_md(fns.allocate, posb[b])
        occ.append(nb_.max_occupancy)
        cells.append(nb_.cell_list_capacity)
        ch = jax.tree_util.tree_map(lambda a, b=b: a[b], cb)
        bcount.append(int(base_candidates(posb[b], ch, skin, 1)[2]))
        half.append(int(_half_need_jit(ch, nb_.idx, posb[b], float(skin))))
    k = max(occ)
    w = max(1, max(half))  # no margin: balanced, the need is set by geometry (ceil(most near pairs / 2))
    # the base table is small (a few pairs per base grain): size it for a dense first layer
    # from the start, so that a layer compacting onto the base never reallocates (recompiles)
    p = max(int(max(bcount) * capacity_multiplier) + 4, base_capacity(chute))
    c = max(cells)
    if min_capacity is not None:
        mk, mp, mc, *mw = min_capacity
        mw = mw[0] if mw else w
        k, p, c, w = max(k, mk), max(p, mp), max(c, mc), max(w, mw)
        if exact:  # resume: the very shapes of the checkpoint (so sums run in the same order)
            k, p, c, w = mk, mp, mc, mw
    k = min(k, chute.n - 1)
    out = make(k, p, c, w)
    if check and bool(jnp.any(out.overflow)):
        raise RuntimeError("neighbour list allocation overflowed: this is a bug (capacities "
                           f"K={k}, cell={c}, W={w})")
    return out, fns


def grown_capacities(contacts: Contacts) -> tuple[int, int, int, int]:
    """Capacities (K, P, cell, W) after an overflowed chunk (``contacts`` at its end): only
    the tables that overflowed grow, the grain table and cell list by 1.25x (jax-md's error
    code bits say which), the base table to 1.25x the most pairs any rebuild needed, the half
    width W to the fullest row any rebuild needed (balanced, it is set by geometry: see
    :func:`half_tables`)."""
    k, p, c, w = capacities(contacts)
    code = np.asarray(jax.device_get(contacts.nbrs.error.code))
    need = int(np.max(np.asarray(jax.device_get(contacts.base_need))))
    w_need = int(np.max(np.asarray(jax.device_get(contacts.half_need))))
    pec = _partition().PEC
    if np.any(code & pec.NEIGHBOR_LIST_OVERFLOW):
        k = int(math.ceil(1.25 * k)) + 1
    if w_need > w:
        w = w_need
    if np.any(code & pec.CELL_LIST_OVERFLOW):
        c = int(math.ceil(1.25 * c)) + 1
    if need > p:
        p = int(math.ceil(1.25 * need)) + 4
    return k, p, c, w


DENSE_NUMBER_DENSITY = 1.0  # grains per d^2 in a dense +-20 % layer (measured: 7 neighbours in r < 1.5 d)
DENSE_HALF_WIDTH = 4  # W of a dense flowing layer, balanced (measured: the Fig. 3 campaign's flows need 4)


def base_capacity(chute: Chute) -> int:
    """Base-table slots for a dense layer on the base: 2.5 per base grain (a dense flowing
    layer has 1.3-1.6 pairs within reach per base grain: benchmarks/bench_dem.py, L_x = 200 d)."""
    return int(math.ceil(2.5 * chute.n_base)) + 4


def dense_capacities(chute: Chute, skin: float) -> tuple[int, int, int, int]:
    """(K, P, cell capacity, W) that a dense layer needs, with jax-md's 1.25 margin: a floor
    for runs that start loose (a pour), so that the compaction does not overflow and
    reallocate (each new shape is a recompile)."""
    r_cut = grain_cutoff(chute, skin)
    k = int(math.ceil(1.25 * math.pi * r_cut**2 * DENSE_NUMBER_DENSITY))
    p = base_capacity(chute)
    cell = max(chute.lx / max(1, int(chute.lx // r_cut)), r_cut)
    c = int(math.ceil(1.25 * cell * cell * DENSE_NUMBER_DENSITY)) + 1
    return min(k, chute.n - 1), p, c, DENSE_HALF_WIDTH


def capacities(contacts: Contacts) -> tuple[int, int, int, int]:
    """(K, P, cell-list capacity, W) of a table, to allocate the same shapes again."""
    return (int(contacts.nbrs.idx.shape[-1]), int(contacts.bi.shape[-1]),
            int(contacts.nbrs.cell_list_capacity), int(contacts.hidx.shape[-2]))


__all__ = ["Contacts", "allocate", "half_tables", "rebuild", "match_dense", "match_sparse",
           "base_candidates", "grain_neighbor_fns", "capacities", "grown_capacities",
           "dense_capacities"]
