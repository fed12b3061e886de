"""DEM flow curves (steady runs over angles x thicknesses) and start/stop angle ensembles.

Flow curves (the input of :mod:`granular_jax.calibrate`):

- per thickness h, ``packings`` packings are prepared (:func:`granular_jax.dem.prepare`: pour,
  flow at 24 deg, settle at 8 deg); they share the grain count (it is fixed by h), so they run
  as one vmapped batch, sharded over the batch axis when there are several devices;
- the batch descends an angle ladder: the highest angle first (from rest, for
  ``first_factor`` x ``duration_s``), then every lower angle from the state of the one above
  (``duration_s`` each). A descending ladder starts every run from a flow close to its own
  steady state, so the transients are short; a run that stops stays in the table, flagged;
- per run, the last ``1 - transient_fraction`` of its time is the measurement window:
  u_top mean and spread (standard deviation of the per-block u_top), and the coarse-grained
  profiles (:func:`granular_jax.dem.measure.profile_sums`, one snapshot per chunk).

Definitions (also in the tables):

- ``flowing``: the mean u_top over the last quarter of the window exceeds ``u_flow``
  (default :data:`U_FLOW` = 5e-3 m/s, seven times the paper's DEM stop threshold);
- ``steady``: flowing, and the mean u_top of the two halves of the window differ by less than
  ``steady_tol`` (default 5 %) of the window mean (the ``drift`` column). A run that is still
  accelerating or decelerating fails this; it is kept and flagged, never dropped;
- bulk bins: above the base surface (z = :data:`Z_BASE` = 1.5 d) by at least ``margin``
  (2 d), below the free surface by at least ``margin``, and phi >= ``phi_min`` (0.3). The free
  surface is the highest bin centre where phi is at least half the median bulk phi;
- phi is the 3D-equivalent volume fraction (mass per x-z area / (rho d), SPEC section 3);
  runs.csv's ``phi`` is its mean over the bulk bins, ``I_mean``/``mu_mean`` the bulk means
  of the local values; ``h_over_d`` is the nominal thickness of :func:`prepare` (mass / (rho
  phi_ref d L_x), phi_ref = 0.52), ``h_surface_over_d`` the measured surface above the base.

Tables written by :func:`flow_curve` (see :mod:`granular_jax.tables`): ``runs.csv`` (all runs),
``local.csv`` (bulk bins of the flowing runs; ``steady`` says whether their run was steady) and
``flowcurve.nc`` (both, as netCDF: dims ``run`` and ``bin``).

Start/stop angles (:func:`start_stop_angles`): start ramps from the settled packings and stop
ramps from steady flow at the ladder's top angle, vmapped over packings x rates, written as
``angles.csv`` in the debias format (``protocol,h_over_d,d_m,rate_deg_s,u_t_m_s,theta_deg``,
one row per packing and ramp; undetected ramps go to ``angles_all.csv`` only).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_positive, check_range, parse_numbers
from ..protocol import STOP_U_DEM, START_U_T, Protocol
from .measure import add_sums, profile_sums, profiles
from .prepare import check_geometry, prepare
from .runs import Sim, advance, chunks_for, constant_angle, new_sim, ramp, series_si, stack_members
from .system import Chute, Law, Units

U_FLOW = 5e-3  # m/s: a run flows if its late mean u_top exceeds this
Z_BASE = 1.5  # d: base surface (mean top of the base grains, see prepare.py)


@dataclasses.dataclass(frozen=True)
class FlowCurveSettings:
    """Everything a flow-curve campaign needs besides the grid (SI / d units as named)."""

    lx: float = 40.0  # period [d]
    packings: int = 2
    seed: int = 0
    stiffness_scale: float = 1e4  # k_n, k_t divided by this (gamma by its sqrt)
    dt_over_tcol: float = 0.1
    duration_s: float = 1.0  # per ladder step [s]
    first_factor: float = 2.0  # the top angle runs first_factor x duration_s (from rest)
    transient_fraction: float = 0.5
    steady_tol: float = 0.05
    u_flow: float = U_FLOW  # m/s
    dz: float = 1.0  # profile bin [d]
    margin: float = 2.0  # d: bulk bins this far from base and surface
    phi_min: float = 0.3
    pour_s: float = 0.4
    flow_s: float = 0.5
    settle_s: float = 0.6
    float32: bool = False

    def validate(self):
        check_positive("lx", self.lx, "d")
        if int(self.packings) < 1:
            raise ValueError(f"packings must be >= 1, got {self.packings}")
        if int(self.seed) < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        check_positive("stiffness-scale", self.stiffness_scale)
        for k in ("duration_s", "first_factor", "u_flow", "dz", "pour_s", "flow_s", "settle_s", "steady_tol"):
            check_positive(k.replace("_", "-"), getattr(self, k))
        check_range("transient-fraction", self.transient_fraction, 0.0, 1.0)
        check_range("phi-min", self.phi_min, 0.0, 1.0)

    def law(self, material=None) -> Law:
        from ..params import Contact, Material
        return Law.from_si(Contact(), material or Material(), self.dt_over_tcol, self.stiffness_scale)

    @property
    def dtype(self):
        return jnp.float32 if self.float32 else jnp.float64


class _History(eqx.Module):
    """Tangential springs of a batch, padded to common shapes (what allocate(old=...) reads)."""

    idx: jnp.ndarray
    shear: jnp.ndarray
    bi: jnp.ndarray
    bk: jnp.ndarray
    bshear: jnp.ndarray


def _padded_history(sims: list[Sim]) -> _History:
    n = sims[0].chute.n
    k = max(int(s.state.contacts.nbrs.idx.shape[-1]) for s in sims)
    p = max(int(s.state.contacts.bi.shape[-1]) for s in sims)

    def pad(a, width, value):
        a = jnp.asarray(a)
        return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])], constant_values=value)

    items = []
    for s in sims:
        c = s.state.contacts
        items.append(_History(pad(c.nbrs.idx, k, n), pad(c.shear, k, 0.0), pad(c.bi, p, n), pad(c.bk, p, n),
                              pad(c.bshear, p, 0.0)))
    return stack_members(items)


def batch_sims(sims: list[Sim], protocols: list[Protocol] | None = None, history=True) -> Sim:
    """One vmapped :class:`Sim` from single packings of one thickness (same grain count).

    The neighbour-search box height (static) is the largest of the members'; tangential
    springs are carried by pair; ``protocols`` (default: each member's own) one per member.
    Sharded over the batch axis when there are several devices and they divide the batch.
    """
    n = {s.chute.n for s in sims}
    if len(n) != 1:
        raise ValueError(f"packings of one batch must have the same grain count, got {sorted(n)}")
    lz = max(s.chute.lz for s in sims)
    chutes = [Chute(s.chute.radius, s.chute.inv_mass, s.chute.inv_inertia, s.chute.n_base, s.chute.lx, lz)
              for s in sims]
    protocols = protocols or [s.protocol for s in sims]
    if len(protocols) != len(sims):
        raise ValueError(f"need one protocol per member ({len(sims)}), got {len(protocols)}")
    st = [s.state for s in sims]
    pos, vel, om = (stack_members([getattr(x, a) for x in st]) for a in ("pos", "vel", "omega"))
    chute, law, prot = stack_members(chutes), stack_members([s.law for s in sims]), stack_members(protocols)
    hist = _padded_history(sims) if history else None
    if jax.device_count() > 1 and len(sims) % jax.device_count() == 0:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        sh = NamedSharding(Mesh(np.array(jax.devices()), ("b",)), PartitionSpec("b"))
        pos, vel, om, chute, law, prot, hist = jax.device_put((pos, vel, om, chute, law, prot, hist), sh)
    s0 = sims[0]
    return new_sim(pos, vel, om, chute, law, prot, s0.units, skin=s0.skin, block_steps=s0.block_steps,
                   blocks_per_chunk=s0.blocks_per_chunk, schedule=s0.schedule, history=hist,
                   max_block_steps=s0.max_block_steps)


def member(sim: Sim, i: int) -> Sim:
    """Member ``i`` of a batched sim as a single sim (same tables, history kept)."""
    take = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731
    ch = take(sim.chute)
    return dataclasses.replace(sim, state=take(sim.state), chute=ch, law=take(sim.law), protocol=take(sim.protocol),
                               batched=False, series={}, profile_sums=None, chunk=0, n_realloc=0)


def _reset(sim: Sim, protocol: Protocol) -> None:
    """Start a new stage: protocol, t = 0, empty series (in place)."""
    sim.protocol = protocol
    sim.state = eqx.tree_at(lambda s: s.step, sim.state, jnp.zeros_like(sim.state.step))
    sim.series, sim.chunk = {}, 0


_batched_sums = jax.jit(jax.vmap(profile_sums, in_axes=(0, 0, 0, None)))


def steady_batch(sim: Sim, angle_deg: float, duration_s: float, *, transient_fraction=0.5, steady_tol=0.05,
                 u_flow=U_FLOW, dz=1.0, on_chunk=None) -> list[dict]:
    """Run a batched sim at a fixed angle for duration_s and measure every member.

    Returns per member: u_top_m_s, u_top_std_m_s (over the window's blocks), u_late_m_s (last
    quarter), drift, flowing, steady (see the module docstring) and ``profiles``
    (:func:`granular_jax.dem.measure.profiles`, internal units). The sim is advanced in place.
    """
    b = int(np.asarray(sim.state.step).shape[0])
    _reset(sim, stack_members([constant_angle(angle_deg)] * b))
    n = chunks_for(sim, duration_s)
    n_tr = min(n - 1, int(round(transient_fraction * n)))
    zmax = float(np.max(np.asarray(sim.state.pos[..., 1]))) + 6.0
    edges = jnp.arange(0.0, zmax + dz, dz, dtype=sim.state.pos.dtype)
    acc = {"sums": None}

    def cb(s, ser):
        if s.chunk > n_tr:
            acc["sums"] = add_sums(acc["sums"], _batched_sums(s.state, s.chute, s.law, edges))
        if on_chunk is not None:
            on_chunk(s, ser)

    advance(sim, n, on_chunk=cb)
    u = series_si(sim)["u_top"][n_tr * sim.blocks_per_chunk:]  # (blocks, B)
    half, q = len(u) // 2, max(1, len(u) // 4)
    mean = u.mean(axis=0)
    drift = np.abs(u[half:].mean(axis=0) - u[:half].mean(axis=0)) / np.maximum(np.abs(mean), 1e-12)
    late = u[-q:].mean(axis=0)
    sums = jax.device_get(acc["sums"])
    out = []
    for i in range(b):
        flowing = bool(late[i] > u_flow)
        pr = profiles(jax.tree_util.tree_map(lambda a, i=i: a[i], sums), np.asarray(edges), sim.chute.lx,
                      math.radians(angle_deg))
        out.append(dict(u_top_m_s=float(mean[i]), u_top_std_m_s=float(u[:, i].std()), u_late_m_s=float(late[i]),
                        drift=float(drift[i]), flowing=flowing, steady=bool(flowing and drift[i] < steady_tol),
                        window_s=float(duration_s * (1 - n_tr / n)), profiles=pr))
    return out


def bulk(pr: dict, margin=2.0, phi_min=0.3, z_base=Z_BASE) -> dict:
    """Bulk bins of a profile (module docstring): mask, z of the surface [d], bulk means."""
    z, phi = np.asarray(pr["z"]), np.nan_to_num(np.asarray(pr["phi"], float))
    dense = phi >= phi_min
    phi_b = float(np.median(phi[dense])) if dense.any() else np.nan
    filled = np.flatnonzero(phi >= 0.5 * phi_b) if dense.any() else np.array([], int)
    z_surf = float(z[filled.max()]) if filled.size else z_base
    mask = dense & (z >= z_base + margin) & (z <= z_surf - margin)
    mask &= np.isfinite(pr["I"]) & np.isfinite(pr["mu"]) & (np.asarray(pr["sigma_zz"]) > 0)
    mean = lambda k: float(np.mean(np.asarray(pr[k])[mask])) if mask.any() else np.nan  # noqa: E731
    return dict(mask=mask, z_surface=z_surf, phi=mean("phi"), I=mean("I"), mu=mean("mu"), n_bins=int(mask.sum()))


def prepare_packings(h_over_d: float, st: FlowCurveSettings, law: Law, units: Units, log=None) -> list[Sim]:
    """``st.packings`` settled packings of thickness h (seeds st.seed, st.seed + 1, ...)."""
    log = log or (lambda m: None)
    sims = []
    for k in range(int(st.packings)):
        sim, info = prepare(h_over_d, st.lx, int(st.seed) + 1000 * k, law, units, pour_s=st.pour_s,
                            flow_s=st.flow_s, settle_s=st.settle_s, dtype=st.dtype, log=log)
        sims.append(sim)
    return sims


def _progress(total, desc, enabled):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="chunk", disable=not enabled, file=sys.stderr)


def ladder(batched: Sim, h_over_d: float, angles_deg, st: FlowCurveSettings, *, first_run: int = 0,
           pbar=None, keep_top=False):
    """Descend the angle ladder with a batched sim. Returns (runs rows, local rows, top_state):
    ``top_state`` is a copy of the batch's state after the top angle (for stop ramps)."""
    units = batched.units
    d_m = units.length
    runs, local = [], []
    top = None
    b = int(np.asarray(batched.state.step).shape[0])
    for j, a in enumerate(sorted(angles_deg, reverse=True)):
        dur = st.duration_s * (st.first_factor if j == 0 else 1.0)
        cb = (lambda s, ser: pbar.update(1)) if pbar is not None else None
        t0 = time.perf_counter()
        res = steady_batch(batched, a, dur, transient_fraction=st.transient_fraction, steady_tol=st.steady_tol,
                           u_flow=st.u_flow, dz=st.dz, on_chunk=cb)
        wall = time.perf_counter() - t0
        if j == 0 and keep_top:
            top = dataclasses.replace(batched, series={})
        for i, r in enumerate(res):
            run = first_run + len(runs)
            bk = bulk(r["profiles"], st.margin, st.phi_min)
            runs.append(dict(run=run, angle_deg=float(a), h_over_d=float(h_over_d), d_m=d_m,
                             u_top_m_s=r["u_top_m_s"], u_top_std_m_s=r["u_top_std_m_s"], phi=bk["phi"],
                             steady=r["steady"], flowing=r["flowing"], drift=r["drift"],
                             u_late_m_s=r["u_late_m_s"], I_mean=bk["I"], mu_mean=bk["mu"],
                             n_bulk_bins=bk["n_bins"], h_surface_over_d=bk["z_surface"] - Z_BASE,
                             packing=i, duration_s=dur, window_s=r["window_s"], lx_over_d=st.lx,
                             stiffness_scale=st.stiffness_scale, wall_s=wall / b))
            if r["flowing"]:
                pr = r["profiles"]
                for k in np.flatnonzero(bk["mask"]):
                    local.append(dict(run=run, z_over_d=float(pr["z"][k] - Z_BASE), I=float(pr["I"][k]),
                                      mu=float(pr["mu"][k]), phi=float(pr["phi"][k]),
                                      shear_rate_1_s=float(pr["shear_rate"][k] / units.time),
                                      sigma_zz_pa=float(pr["sigma_zz"][k] * units.stress),
                                      u_m_s=float(pr["u"][k] * units.velocity), steady=r["steady"]))
    return runs, local, top


def ladder_chunks(batched_or_sim: Sim, angles, st: FlowCurveSettings) -> int:
    n = sum(chunks_for(batched_or_sim, st.duration_s * (st.first_factor if j == 0 else 1.0))
            for j in range(len(angles)))
    return n


def check_grid(h_list, angles):
    h_list, angles = list(h_list), list(angles)
    if not h_list:
        raise ValueError("h: no thicknesses given")
    if not angles:
        raise ValueError("angle: no angles given")
    for h in h_list:
        check_positive("h", h, "d")
    check_range("angle", angles, 0.0, 90.0, "deg")
    return h_list, angles


def flow_curve(h_list, angles, st: FlowCurveSettings = FlowCurveSettings(), out: str | None = None,
               progress=True, log=None, keep=False):
    """Steady runs over angles x thicknesses (see the module docstring).

    h_list: thicknesses [d]; angles: [deg]. Writes runs.csv, local.csv, flowcurve.nc to
    ``out`` when given. Returns (runs rows, local rows[, {h: (settled sims, top batched sim)}
    with ``keep``]).
    """
    h_list, angles = check_grid(h_list, angles)
    st.validate()
    for h in h_list:
        check_geometry(h, st.lx)
    from ..params import Material
    mat = Material()
    units, law = Units.of(mat), st.law(mat)
    runs, local, kept = [], [], {}
    for h in h_list:
        sims = prepare_packings(h, st, law, units, log=log)
        settled = [dataclasses.replace(s, series={}) for s in sims] if keep else None
        bsim = batch_sims(sims)
        pbar = _progress(ladder_chunks(bsim, angles, st), f"flow curve h = {h:g} d", progress)
        r, lo, top = ladder(bsim, h, angles, st, first_run=len(runs), pbar=pbar, keep_top=keep)
        pbar.close()
        runs += r
        local += lo
        if keep:
            kept[h] = (settled, top, max(angles))
        if out is not None:  # after every thickness: a partial table survives an interruption
            write_tables(out, runs, local, st)
    return (runs, local, kept) if keep else (runs, local)


def write_tables(out: str, runs: list[dict], local: list[dict], st: FlowCurveSettings | None = None) -> dict:
    """runs.csv, local.csv (via granular_jax.tables) and flowcurve.nc in ``out``; returns paths."""
    import xarray as xr

    from ..io import write_json, write_netcdf
    from ..tables import LOCAL_COLUMNS, write_local, write_runs
    os.makedirs(out, exist_ok=True)
    paths = dict(runs=os.path.join(out, "runs.csv"), local=os.path.join(out, "local.csv"),
                 netcdf=os.path.join(out, "flowcurve.nc"), settings=os.path.join(out, "settings.json"))
    write_runs(paths["runs"], runs)
    if local:
        write_local(paths["local"], local)
    else:  # a header-only table: no flowing run
        from ..io import atomic_write

        def w(tmp):
            with open(tmp, "w") as f:
                f.write(",".join(LOCAL_COLUMNS) + "\n")
        atomic_write(paths["local"], w)
    cols = {k: np.asarray([r[k] for r in runs]) for k in runs[0]}
    ds = xr.Dataset({k: ("run", v) for k, v in cols.items() if k != "run"}, coords=dict(run=cols["run"]))
    if local:
        lc = {k: np.asarray([r[k] for r in local]) for k in local[0]}
        for k, v in lc.items():
            ds[f"local_{k}"] = ("bin", v)
    ds.attrs.update(description="granular_jax DEM flow curve: runs (dim run) and bulk depth bins (dim bin); "
                    "phi is the 3D-equivalent volume fraction", steady_criterion="flowing and |drift| < steady_tol")
    if st is not None:
        ds.attrs.update({f"settings_{k}": float(v) for k, v in dataclasses.asdict(st).items()})
        write_json(paths["settings"], dataclasses.asdict(st))
    write_netcdf(paths["netcdf"], ds)
    return paths


def start_stop_angles(kept: dict, rates, st: FlowCurveSettings, *, start_theta0=14.0, u_start=START_U_T,
                      u_stop=STOP_U_DEM, window_s=0.01, max_duration_s=None, out=None, progress=True):
    """DEM start and stop ramps for several packings and rates; rows in the debias format.

    kept: {h: (settled single sims, batched sim flowing at theta_top, theta_top)} as
    :func:`flow_curve` returns with ``keep=True`` (or :func:`packings_for_angles`). Start ramps
    begin at rest at ``start_theta0`` (the settled packing, tilted at once), stop ramps from
    the steady flow at theta_top; each (protocol, h) is one batch of packings x rates.
    Writes angles.csv (detected ramps) and angles_all.csv (all) to ``out``.
    """
    rates = [float(r) for r in rates]
    check_positive("rate", rates, "deg/s")
    rows = []
    for h, (settled, top, theta_top) in kept.items():
        d_m = settled[0].units.length
        for prot in ("start", "stop"):
            if prot == "start":
                members = [s for _ in rates for s in settled]
                protos = [Protocol.start(r, u_start, start_theta0) for r in rates for _ in settled]
                span = 90.0 - start_theta0
            else:
                singles = [member(top, i) for i in range(len(settled))]
                members = [s for _ in rates for s in singles]
                protos = [Protocol.stop(r, u_stop, theta_top) for r in rates for _ in singles]
                span = theta_top
            bsim = batch_sims(members, protos)
            _reset(bsim, bsim.protocol)
            dur = max_duration_s or min(60.0, span / min(rates))
            pbar = _progress(None, f"{prot} ramps h = {h:g} d", progress)
            res = ramp(bsim, window_s=window_s, max_duration_s=dur, on_chunk=lambda s, ser, pb=pbar: pb.update(1))
            pbar.close()
            for k, (r, th, ok) in enumerate(zip([r for r in rates for _ in settled], res["theta_detect_deg"],
                                               res["detected"])):
                rows.append(dict(protocol=prot, h_over_d=float(h), d_m=d_m, rate_deg_s=r,
                                 u_t_m_s=u_start if prot == "start" else u_stop, theta_deg=float(th),
                                 detected=bool(ok), packing=k % len(settled),
                                 theta0_deg=start_theta0 if prot == "start" else float(theta_top)))
            if out is not None:
                write_angles(out, rows)
    return rows


def write_angles(out: str, rows: list[dict]) -> dict:
    from ..io import write_csv
    os.makedirs(out, exist_ok=True)
    paths = dict(angles=os.path.join(out, "angles.csv"), all=os.path.join(out, "angles_all.csv"))
    write_csv(paths["all"], rows)
    det = [r for r in rows if r["detected"]]
    if det:
        write_csv(paths["angles"], det)
    return paths


def packings_for_angles(h_list, theta_top: float, st: FlowCurveSettings, flow_s: float | None = None, log=None):
    """Settled packings and a batch flowing at theta_top per h (when no flow curve was run)."""
    from ..params import Material
    mat = Material()
    units, law = Units.of(mat), st.law(mat)
    kept = {}
    for h in h_list:
        check_geometry(h, st.lx)
        sims = prepare_packings(h, st, law, units, log=log)
        settled = [dataclasses.replace(s, series={}) for s in sims]
        b = batch_sims(sims)
        steady_batch(b, theta_top, flow_s or st.duration_s, dz=st.dz)
        kept[h] = (settled, b, float(theta_top))
    return kept


# ---------------------------------------------------------------------------------------- CLI


def _settings(args) -> FlowCurveSettings:
    return FlowCurveSettings(lx=args.lx, packings=args.packings, seed=args.seed,
                             stiffness_scale=args.stiffness_scale, dt_over_tcol=args.dt, duration_s=args.duration,
                             first_factor=args.first_factor, steady_tol=args.steady_tol, u_flow=args.u_flow,
                             pour_s=args.pour_s, flow_s=args.flow_s, settle_s=args.settle_s,
                             float32=bool(args.float32))


def _check_out(path):
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise ValueError(f"out: directory {parent!r} does not exist")
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"out: {path!r} exists and is not a directory")


def cmd_flow_curve(args) -> int:
    h_list, angles = check_grid(parse_numbers("h", args.h), parse_numbers("angle", args.angle))
    st = _settings(args)
    st.validate()
    for h in h_list:
        check_geometry(h, st.lx)
    rates = parse_numbers("rates", args.rates) if args.rates else []
    if rates:
        check_positive("rates", rates, "deg/s")
    _check_out(args.out)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    t0 = time.perf_counter()
    log = (lambda m: print(m, file=sys.stderr)) if not args.quiet else None
    runs, local, kept = flow_curve(h_list, angles, st, out=args.out, progress=not args.quiet, log=log, keep=True)
    n_st = sum(r["steady"] for r in runs)
    n_fl = sum(r["flowing"] for r in runs)
    print(f"wrote {args.out}/runs.csv, local.csv, flowcurve.nc: {len(runs)} runs, {n_fl} flowing, {n_st} steady, "
          f"{len(local)} bulk bins ({time.perf_counter() - t0:.0f} s)")
    if rates:
        rows = start_stop_angles(kept, rates, st, out=args.out, progress=not args.quiet)
        print(f"wrote {args.out}/angles.csv: {sum(r['detected'] for r in rows)} of {len(rows)} ramps detected")
    return 0


def cmd_angles(args) -> int:
    h_list = parse_numbers("h", args.h)
    for h in h_list:
        check_positive("h", h, "d")
    rates = parse_numbers("rates", args.rates)
    check_positive("rates", rates, "deg/s")
    check_range("theta-top", args.theta_top, 0.0, 90.0, "deg")
    check_range("theta0", args.theta0, 0.0, 90.0, "deg")
    st = _settings(args)
    st.validate()
    for h in h_list:
        check_geometry(h, st.lx)
    _check_out(args.out)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    log = (lambda m: print(m, file=sys.stderr)) if not args.quiet else None
    kept = packings_for_angles(h_list, args.theta_top, st, log=log)
    rows = start_stop_angles(kept, rates, st, start_theta0=args.theta0, out=args.out, progress=not args.quiet)
    print(f"wrote {args.out}/angles.csv: {sum(r['detected'] for r in rows)} of {len(rows)} ramps detected")
    return 0


def _common(p):
    p.add_argument("--h", default="20,30", help="thicknesses [d], list or start:stop:step")
    p.add_argument("--lx", type=float, default=40.0, help="period in x [d]")
    p.add_argument("--packings", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stiffness-scale", type=float, default=1e4, help="divide k_n, k_t by this")
    p.add_argument("--dt", type=float, default=0.1, help="time step [t_col]")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per ladder step")
    p.add_argument("--first-factor", type=float, default=2.0, help="top angle runs this x duration")
    p.add_argument("--steady-tol", type=float, default=0.05, help="max relative drift of u_top")
    p.add_argument("--u-flow", type=float, default=U_FLOW, help="flowing if late u_top > this [m/s]")
    p.add_argument("--pour-s", type=float, default=0.4)
    p.add_argument("--flow-s", type=float, default=0.5)
    p.add_argument("--settle-s", type=float, default=0.6)
    p.add_argument("--float32", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out", required=True)


def register(sub) -> None:
    """Add ``flow-curve`` and ``angles`` to the ``granular-jax dem`` subparsers."""
    p = sub.add_parser("flow-curve", help="steady runs over angles x thicknesses -> runs.csv, local.csv")
    _common(p)
    p.add_argument("--angle", default="20:26:1", help="angles [deg], list or start:stop:step")
    p.add_argument("--rates", default="", help="also start/stop ramps at these rates [deg/s] -> angles.csv")
    p.set_defaults(func=cmd_flow_curve)
    a = sub.add_parser("angles", help="start/stop ramps of several packings -> angles.csv (debias format)")
    _common(a)
    a.add_argument("--rates", default="10,20", help="ramp rates [deg/s]")
    a.add_argument("--theta-top", type=float, default=26.0, help="stop ramps start from steady flow here [deg]")
    a.add_argument("--theta0", type=float, default=14.0, help="start ramps start at rest here [deg]")
    a.set_defaults(func=cmd_angles)


__all__ = ["FlowCurveSettings", "flow_curve", "steady_batch", "ladder", "bulk", "batch_sims", "member",
           "prepare_packings", "start_stop_angles", "packings_for_angles", "write_tables", "write_angles",
           "U_FLOW", "Z_BASE"]
