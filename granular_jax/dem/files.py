"""Files of the particle model: packings, checkpoints and records (.npz, written atomically,
read with ``allow_pickle=False``), snapshots (extended XYZ) and ``profiles.csv`` (the tables
``timeseries.csv`` and ``result.json`` are written by :mod:`granular_jax.tables`).

A packing/checkpoint .npz holds, in internal units (length d, time sqrt(d/g), mass rho d^3;
the SI values of d, g, rho are in ``meta``): pos (N, 2), vel (N, 2), omega (N,),
diameter (N,), force, torque, the contact history (idx, shear, bi, bk, bshear) and the
table capacities, plus ``meta`` (JSON: kind, all parameters, package version).

A record .npz (:func:`save_record`, :func:`load_record`; the campaign stages of
:mod:`granular_jax.dem.stages`) holds a tree of dicts, lists, numbers, strings, arrays and the
package's modules (a whole (batched) :class:`~granular_jax.dem.sim.Sim` by
:func:`sim_record`): its structure as JSON in ``meta["record"]``, its arrays as entries
``r<k>`` of the npz.
"""

from __future__ import annotations

import dataclasses
import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__
from ..io import atomic_write, write_csv
from ..params import Contact, Material
from ..protocol import START_THETA0_DEG, Protocol
from .measure import ProfileSums
from .neighbors import History, capacities
from .open_chute import OpenEnd
from .sim import MAX_BLOCK_STEPS, Sim, new_sim
from .system import Chute, Law, Units

FORMAT = "granular_jax.dem/1"


def save_state(path: str, sim: Sim, meta: dict, kind: str = "packing", extra: dict | None = None) -> None:
    """Write a single-system Sim (state, grains, history, capacities) atomically; ``extra``
    arrays are stored as ``x_<name>``, a running steady measurement (``sim.profile_sums``)
    as ``ps_<field>`` (see :func:`profile_sums_from`)."""
    if sim.batched:
        raise ValueError("save_state takes a single system; save batch members one by one")
    st, c = sim.state, sim.state.contacts
    k, p, cc, w = capacities(c)
    meta = dict(meta, format=FORMAT, kind=kind, version=__version__, n_base=sim.chute.n_base, lx=sim.chute.lx,
                lz=sim.chute.lz, capacities=[k, p, cc, w], block_steps=sim.block_steps, skin=sim.skin,
                max_block_steps=sim.max_block_steps,
                blocks_per_chunk=sim.blocks_per_chunk, chunk=sim.chunk)
    arrays = dict(pos=st.pos, vel=st.vel, omega=st.omega, force=st.force, torque=st.torque, step=st.step,
                  n_sliding=st.n_sliding, diameter=2 * sim.chute.radius, idx=c.nbrs.idx, shear=c.shear,
                  bi=c.bi, bk=c.bk, bshear=c.bshear)
    arrays = {kk: np.asarray(v) for kk, v in arrays.items()}
    held = (np.asarray(sim.chute.inv_mass) == 0) & (np.arange(sim.chute.n) >= sim.chute.n_base)
    if held.any():  # an open chute's walls and removed grains
        arrays["fixed"] = held
    if sim.open_end is not None:
        meta["open_end"] = sim.open_end.to_meta()
    for kk, v in (extra or {}).items():
        arrays["x_" + kk] = np.asarray(v)
    if getattr(sim, "profile_sums", None) is not None:
        for f in dataclasses.fields(sim.profile_sums):
            arrays["ps_" + f.name] = np.asarray(getattr(sim.profile_sums, f.name))
    arrays["meta"] = np.array(json.dumps(meta))

    def w(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    atomic_write(path, w)


def read_npz(path: str):
    """(arrays, meta) or ValueError with one line if ``path`` is not one of our files."""
    if not os.path.isfile(path):
        raise ValueError(f"packing: no such file {path!r}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except Exception:
        raise ValueError(f"packing: {path!r} is not a granular_jax DEM packing (.npz with meta)") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"packing: {path!r} is not a granular_jax DEM packing (format {meta.get('format')!r})")
    for key in ("pos", "vel", "omega", "diameter", "idx", "shear", "bi", "bk", "bshear"):
        if key not in arrays:
            raise ValueError(f"packing: {path!r} lacks {key!r}")
    check_state(path, arrays, meta)
    return arrays, meta


def check_state(path: str, arrays: dict, meta: dict) -> None:
    """Raise a one-line ValueError naming ``path``, the array and the first bad grain unless
    the arrays of a packing / checkpoint are a state a run can start from: shapes that agree
    (pos, vel (N, 2); omega, diameter (N,); force (N, 2), torque (N,), idx and shear (N, K),
    bi, bk, bshear (P,) where present), finite values, diameters > 0, and every mobile grain
    inside the box (x in [0, lx], 0 <= z <= lz - 3 d: the bound the driver asserts after every
    chunk) -- so that a damaged file is refused at load, not run into a blow-up."""
    def bad(text):
        raise ValueError(f"packing: {path!r}: {text}")

    d = np.asarray(arrays["diameter"])
    if d.ndim != 1 or d.size == 0:
        bad(f"'diameter' must have shape (N,), got {d.shape}")
    n = d.size
    want = dict(pos=(n, 2), vel=(n, 2), omega=(n,), force=(n, 2), torque=(n,))
    for key, shape in want.items():
        if key in arrays and np.shape(arrays[key]) != shape:
            bad(f"{key!r} has shape {np.shape(arrays[key])}, 'diameter' {d.shape}: they must be {shape}")
    for key in ("idx", "shear"):
        if np.ndim(arrays[key]) != 2 or np.shape(arrays[key])[0] != n:
            bad(f"{key!r} has shape {np.shape(arrays[key])}, must be ({n}, K)")
    if np.shape(arrays["idx"]) != np.shape(arrays["shear"]):
        bad(f"'shear' has shape {np.shape(arrays['shear'])}, 'idx' {np.shape(arrays['idx'])}: they must agree")
    for key in ("bi", "bk", "bshear"):
        if np.ndim(arrays[key]) != 1 or np.shape(arrays[key]) != np.shape(arrays["bi"]):
            bad(f"{key!r} has shape {np.shape(arrays[key])}, must be (P,) as 'bi' {np.shape(arrays['bi'])}")
    if "fixed" in arrays and np.shape(arrays["fixed"]) != (n,):
        bad(f"'fixed' has shape {np.shape(arrays['fixed'])}, must be ({n},)")
    for key in ("pos", "vel", "omega", "diameter", "force", "torque", "shear", "bshear"):
        if key not in arrays:
            continue
        a = np.asarray(arrays[key])
        if not np.issubdtype(a.dtype, np.number):
            bad(f"{key!r} must be numeric, got dtype {a.dtype}")
        ok = np.isfinite(a)
        if not ok.all():
            i = int(np.argwhere(~ok)[0][0])
            bad(f"{key!r} of grain {i} is not finite ({a.reshape(a.shape[0], -1)[i].tolist()})"
                if a.ndim >= 1 and a.shape[0] == n else f"{key!r} holds a non-finite value")
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        bad(f"'diameter' of grain {i} must be > 0, got {d[i]:g}")
    for key in ("n_base", "lx", "lz"):
        if not isinstance(meta.get(key), (int, float)) or not np.isfinite(meta[key]) or meta[key] < 0:
            bad(f"meta {key!r} must be a number >= 0, got {meta.get(key)!r}")
    idx = np.asarray(arrays["idx"])
    if idx.size and (not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() > n):
        bad(f"'idx' must hold grain indices in [0, {n}]")
    pos, lx, lz = np.asarray(arrays["pos"], float), float(meta["lx"]), float(meta["lz"])
    mobile = np.arange(n) >= int(meta["n_base"])
    if "fixed" in arrays:
        mobile &= ~np.asarray(arrays["fixed"], bool)
    out = mobile & ((pos[:, 0] < 0) | (pos[:, 0] > lx) | (pos[:, 1] < 0) | (pos[:, 1] > lz - 3.0))
    if out.any():
        i = int(np.argmax(out))
        bad(f"'pos' of grain {i} ({pos[i, 0]:g}, {pos[i, 1]:g}) d is outside the box (x in [0, {lx:g}], "
            f"z in [0, lz - 3 = {lz - 3:g}] d)")


def packing_hash(arrays: dict) -> str:
    """sha256 of a packing's content (the arrays of the state a run starts from, by name, dtype,
    shape and bytes; not the file's bytes, which hold the meta and zip times): the packing's
    identity in a checkpoint (a resume must start from the same packing)."""
    import hashlib
    h = hashlib.sha256()
    for key in ("pos", "vel", "omega", "diameter", "idx", "shear", "bi", "bk", "bshear", "fixed"):
        if key in arrays:
            a = np.ascontiguousarray(arrays[key])
            h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def _profile_sums_from(arrays: dict):
    """The running steady-measurement sums stored by :func:`save_state`, or None."""
    if "ps_mass" not in arrays:
        return None
    return ProfileSums(**{f.name: jnp.asarray(arrays["ps_" + f.name]) for f in dataclasses.fields(ProfileSums)})


def packing_meta(info: dict, material: Material, contact: Contact, stiffness_scale: float,
                 dt_over_tcol: float) -> dict:
    """The ``meta`` of a packing file: :func:`~granular_jax.dem.prepare.prepare`'s info, the
    material and contact (Table I) and the law's stiffness scale and time step."""
    return dict(info, material=_fields(material), contact=_fields(contact), stiffness_scale=float(stiffness_scale),
                dt_over_tcol=float(dt_over_tcol), phi_ref=float(material.phi))


def _fields(module) -> dict:
    return {f.name: float(getattr(module, f.name)) for f in dataclasses.fields(module)}


def _law_from_meta(meta: dict, stiffness_scale=None, dt_over_tcol=None) -> Law:
    mat = Material(**meta["material"])
    con = Contact(**meta["contact"])
    s = meta["stiffness_scale"] if stiffness_scale is None else stiffness_scale
    r = meta["dt_over_tcol"] if dt_over_tcol is None else dt_over_tcol
    return Law.from_si(con, mat, r, s)


def load_sim(path: str, *, dtype=jnp.float64, protocol=None, stiffness_scale=None, dt_over_tcol=None,
             exact: bool = False):
    """A Sim from a packing or checkpoint. exact=True restores capacities, forces and the
    step counter bit for bit (resume); otherwise the tables get the capacities the packing
    was saved with when they hold it, else are sized to it and at least those (so that runs
    from one packing, and the run that made it, have the same shapes: one compiled chunk),
    and the step counter starts at 0. Returns (sim, meta, arrays)."""
    a, meta = read_npz(path)
    units = Units.of(Material(**meta["material"]))
    law = _law_from_meta(meta, stiffness_scale, dt_over_tcol).astype(dtype)
    chute = Chute.build(a["diameter"], meta["n_base"], meta["lx"], meta["lz"], dtype, fixed=a.get("fixed"))
    hist = History(jnp.asarray(a["idx"]), jnp.asarray(a["shear"], dtype), jnp.asarray(a["bi"]),
                   jnp.asarray(a["bk"]), jnp.asarray(a["bshear"], dtype))
    protocol = Protocol.constant(meta.get("rest_deg", START_THETA0_DEG)) if protocol is None else protocol
    kw = dict(skin=meta["skin"], block_steps=meta["block_steps"], blocks_per_chunk=meta["blocks_per_chunk"],
              max_block_steps=meta.get("max_block_steps", MAX_BLOCK_STEPS), history=hist)
    if "capacities" in meta:
        kw.update(min_capacity=tuple(meta["capacities"]), fit_capacity=not exact)
    if exact:
        kw.update(exact_capacity=True, force=a["force"],
                  torque=a["torque"], n_sliding=a["n_sliding"], step=int(a["step"]))
    sim = new_sim(jnp.asarray(a["pos"], dtype), jnp.asarray(a["vel"], dtype), jnp.asarray(a["omega"], dtype),
                  chute, law, protocol, units, **kw)
    if exact:
        sim = sim.replace(chunk=int(meta.get("chunk", 0)))
    if "open_end" in meta:
        sim = sim.replace(open_end=OpenEnd.from_meta(meta["open_end"]))
    return sim, meta, a


def read_meta(path: str) -> dict:
    """The ``meta`` of one of our .npz files (a packing, a checkpoint, a record) without its
    arrays; ValueError with one line otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
    except Exception:
        raise ValueError(f"{path!r} is not a granular_jax DEM file (.npz with meta)") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path!r} is not a granular_jax DEM file (format {meta.get('format')!r})")
    return meta


def load_checkpoint(path: str, *, dtype=jnp.float64):
    """A run's checkpoint (:func:`save_checkpoint`), restored bit for bit. Returns (sim, meta,
    resume) with resume = dict(stage, series, sums) for
    :func:`granular_jax.dem.protocol_run.run_protocol`."""
    if "record" in read_meta(path):  # a batch: a record of the whole vmapped Sim
        rec, meta = load_record(path)
        sim = sim_from_record(rec["sim"]).replace(chunk=int(meta.get("chunk", 0)))
        series = {k: (np.asarray(v),) for k, v in rec["series"].items()}
        sums = rec["sums"]
    else:
        sim, meta, arrays = load_sim(path, dtype=dtype, exact=True)
        series = {k[2:]: tuple(np.asarray(v)[None]) for k, v in arrays.items() if k.startswith("x_")}
        sums = _profile_sums_from(arrays)
    if "run_stage" not in meta:
        raise ValueError(f"resume: {path!r} is not a checkpoint of a run (no run stage)")
    sim = sim.replace(stage=int(meta["run_stage"]))
    return sim, meta, dict(stage=sim.stage, series=series, sums=sums)


def save_checkpoint(path: str, sim: Sim, meta: dict, **more) -> None:
    """Save a running stage (state, stage index ``sim.stage``, series, running profile sums)
    so that :func:`load_checkpoint` continues it exactly; ``more`` goes into ``meta``. A
    single system is a packing-like file (:func:`save_state`, the series as ``x_<name>``), a
    batch a record of the whole Sim (:func:`sim_record`)."""
    extra = {k: np.concatenate(v, 0) for k, v in sim.series.items()}
    meta = dict(meta, run_stage=sim.stage, **more)
    if sim.batched:
        sums = None if sim.profile_sums is None else jax.device_get(sim.profile_sums)
        save_record(path, dict(sim=sim_record(sim), series=extra, sums=sums), dict(meta, chunk=sim.chunk),
                    kind="checkpoint")
    else:
        save_state(path, sim, meta, kind="checkpoint", extra=extra)


def write_xyz(path: str, sim: Sim, time_s: float, append: bool = True) -> None:
    """Extended XYZ frame (OVITO / ParaView / ASE read it): SI positions with y = 0, radius,
    velocity, angular velocity (about y), fixed flag (species B base, W an open chute's walls and
    parked grains, G mobile)."""
    if sim.batched:
        raise ValueError("write_xyz takes a single system")
    u = sim.units
    pos = np.asarray(sim.state.pos) * u.length
    vel = np.asarray(sim.state.vel) * u.velocity
    om = np.asarray(sim.state.omega) / u.time
    rad = np.asarray(sim.chute.radius) * u.length
    n = pos.shape[0]
    lx, lz = sim.chute.lx * u.length, sim.chute.lz * u.length
    d = 2 * rad.max()
    lines = [str(n), f'Lattice="{lx:.9g} 0 0 0 {d:.9g} 0 0 0 {lz:.9g}" Properties=species:S:1:pos:R:3:radius:R:1:'
             f'velo:R:3:omega:R:3:fixed:I:1 Time={time_s:.9g} pbc="T F F"']
    held = np.asarray(sim.chute.inv_mass) == 0
    for i in range(n):
        sp = "B" if i < sim.chute.n_base else ("W" if held[i] else "G")
        lines.append(f"{sp} {pos[i, 0]:.9g} 0 {pos[i, 1]:.9g} {rad[i]:.6g} {vel[i, 0]:.6g} 0 {vel[i, 1]:.6g} "
                     f"0 {om[i]:.6g} 0 {int(held[i])}")
    with open(path, "a" if append else "w") as f:
        f.write("\n".join(lines) + "\n")


def write_profiles(path: str, pr: dict, units: Units) -> None:
    """``profiles.csv`` of a steady run (atomic): the profiles of
    :func:`granular_jax.dem.measure.profiles` in SI (z_m, phi, u_m_s, shear_rate_1_s, the
    stresses in Pa, I, mu)."""
    u = units
    out = dict(z_m=pr["z"] * u.length, phi=pr["phi"], u_m_s=pr["u"] * u.velocity,
               shear_rate_1_s=pr["shear_rate"] / u.time)
    for k in ("sigma_xz", "sigma_zz", "sigma_xz_kinetic", "sigma_zz_kinetic", "sigma_xz_contact",
              "sigma_zz_contact", "weight_above"):
        out[k + "_pa"] = pr[k] * u.stress
    out["I"] = pr["I"]
    out["mu"] = pr["mu"]
    write_csv(path, out)


# ------------------------------------------------------------------ records


_MODULES = {c.__name__: c for c in (Chute, Law, Protocol, Units, History, ProfileSums)}


def _encode(obj, arrays: dict):
    """The JSON description of ``obj``; its arrays go into ``arrays`` (``r<k>``)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return {"value": obj}
    if isinstance(obj, dict):
        return {"dict": [[k, _encode(v, arrays)] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return {"list" if isinstance(obj, list) else "tuple": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, OpenEnd):
        return {"open_end": obj.to_meta()}
    if isinstance(obj, eqx.Module) and _MODULES.get(type(obj).__name__) is type(obj):
        return {"module": type(obj).__name__,
                "fields": {f.name: _encode(getattr(obj, f.name), arrays) for f in dataclasses.fields(obj)}}
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        key = f"r{len(arrays)}"
        arrays[key] = np.asarray(jax.device_get(obj))
        return {"array": key}
    raise TypeError(f"record: cannot store a {type(obj).__name__}")


def _decode(d: dict, arrays: dict):
    if "value" in d:
        return d["value"]
    if "dict" in d:
        return {k: _decode(v, arrays) for k, v in d["dict"]}
    if "list" in d:
        return [_decode(v, arrays) for v in d["list"]]
    if "tuple" in d:
        return tuple(_decode(v, arrays) for v in d["tuple"])
    if "open_end" in d:
        return OpenEnd.from_meta(d["open_end"])
    if "module" in d:
        fields = {k: _decode(v, arrays) for k, v in d["fields"].items()}
        fields = {k: jnp.asarray(v) if isinstance(v, np.ndarray) else v for k, v in fields.items()}
        return _MODULES[d["module"]](**fields)
    a = arrays[d["array"]]
    return a[()] if a.ndim == 0 else a


def save_record(path: str, record, meta: dict, kind: str = "record") -> None:
    """Write ``record`` (see the module docstring) atomically to ``path`` (.npz), ``meta`` beside it."""
    arrays = {}
    desc = _encode(record, arrays)
    arrays["meta"] = np.array(json.dumps(dict(meta, format=FORMAT, kind=kind, version=__version__, record=desc)))

    def w(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    atomic_write(path, w)


def load_record(path: str):
    """(record, meta) of a file of :func:`save_record`; ValueError with one line otherwise."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except Exception:
        raise ValueError(f"record: {path!r} is not a granular_jax DEM record (.npz with meta)") from None
    if meta.get("format") != FORMAT or "record" not in meta:
        raise ValueError(f"record: {path!r} is not a granular_jax DEM record (format {meta.get('format')!r})")
    return _decode(meta.pop("record"), arrays), meta


def sim_record(sim: Sim) -> dict:
    """The record of a (batched) Sim: arrays, modules and the contact history, everything
    :func:`sim_from_record` needs to restore it bit for bit (not its series)."""
    st, c = sim.state, sim.state.contacts
    get = jax.device_get
    return dict(pos=get(st.pos), vel=get(st.vel), omega=get(st.omega), force=get(st.force),
                torque=get(st.torque), n_sliding=get(st.n_sliding), step=int(np.asarray(st.step).reshape(-1)[0]),
                chute=get(sim.chute), law=get(sim.law), protocol=get(sim.protocol), units=sim.units,
                history=get(History(c.nbrs.idx, c.shear, c.bi, c.bk, c.bshear)),
                capacities=list(capacities(c)), skin=sim.skin, block_steps=sim.block_steps,
                blocks_per_chunk=sim.blocks_per_chunk, max_block_steps=sim.max_block_steps,
                schedule=sim.schedule, open_end=sim.open_end)


def sim_from_record(d: dict) -> Sim:
    """The Sim of :func:`sim_record`, bit for bit (forces, step counter and capacities included)."""
    j = lambda x: jax.tree_util.tree_map(jnp.asarray, x)  # noqa: E731
    sim = new_sim(jnp.asarray(d["pos"]), jnp.asarray(d["vel"]), jnp.asarray(d["omega"]), j(d["chute"]),
                  j(d["law"]), j(d["protocol"]), d["units"], skin=d["skin"], block_steps=d["block_steps"],
                  blocks_per_chunk=d["blocks_per_chunk"], schedule=d["schedule"], history=j(d["history"]),
                  step=d["step"], max_block_steps=d["max_block_steps"], min_capacity=tuple(d["capacities"]),
                  exact_capacity=True, force=d["force"], torque=d["torque"], n_sliding=d["n_sliding"])
    return sim.replace(open_end=d.get("open_end"))
