"""LAMMPS (GRANULAR package) as the second engine of the same chute: export, run, import.

``export`` writes a packing (or a :class:`~granular_jax.dem.sim.Sim`) as a LAMMPS data
file and an input script that runs the protocol of ``dem run``; ``run`` starts ``lmp``
(serial or ``mpiexec -n``) with a progress bar read from its thermo output; ``import_run``
turns its output into the files ``dem run`` writes (``timeseries.csv``, ``result.json``,
``profiles.csv``: :mod:`granular_jax.tables`, :func:`granular_jax.dem.files.write_profiles`).

The mapping (our internal units are LAMMPS ``units lj``: length d, time sqrt(d/g), mass
rho d^3, so dt, k_n, gamma_n... are the numbers of :class:`~granular_jax.dem.system.Law`):

- frame: our (x, z) is LAMMPS's (x, y) (``dimension 2``); our rotation about +y is a
  rotation about -z there, so omega_lammps = -omega (and torques likewise);
- grains: ``atom_style sphere``, density 1 and the diameter: LAMMPS keeps the 3D sphere mass
  (pi/6) d_i^3 in 2D, and ``fix nve/sphere`` uses I = 0.4 m r^2, as we do (checked by
  :func:`check_masses` on the exported file); the base is type 2, ``fix freeze`` (its
  contacts then use the mobile grain's mass as m_eff, as our 1/m = 0) and its own pairs are
  excluded from the neighbour lists (we have no base-base contacts);
- contact law (eqs A3-A5): ``pair_style gran/hooke/history k_n k_t gamma_n 0 mu* 0``
  (``pair = "hooke"``, the default): F_n = k_n delta - gamma_n m_eff u_n (no clipping), the
  Coulomb cap mu* |F_n| on the elastic + damping normal force, the spring reset to the limit
  on sliding, lever arm R_i, as ours. One difference remains: it *projects* the spring onto
  the new tangent plane each step (its length shrinks by cos(dphi), a relative dphi^2/2 per
  step, dphi the rotation of the pair in one step), where eq A5 in 2D rotates it at constant
  length (our scalar s += u_t dt). ``pair = "granular"`` (``pair_style granular``, hooke +
  ``linear_history`` + ``damping mass_velocity``) rotates at constant length as we do but
  puts the tangential force at R_i - delta/2 (torque lever arm), a relative delta/(2R)
  difference that is far larger (tests/dem/test_lammps.py measures both);
- integrator: LAMMPS velocity Verlet (``fix nve/sphere``) is ours: half kick, drift, forces
  from the half-step velocities, half kick;
- gravity: ``fix gravity 1 vector sin(theta) -cos(theta) 0`` with theta(t) from
  :class:`~granular_jax.protocol.Protocol` evaluated every step at t = step dt (forces at
  step n+1 use theta((n+1) dt), as ours);
- u_top (:func:`granular_jax.dem.measure.u_top`): x bins of L_x/round(L_x) (``compute
  chunk/atom``), the local top max(z_i + R_i) per bin, surface grains within 1 d of it, the
  mean of the per-bin mean velocities over occupied bins, sampled every ``sample_every``
  steps; the detection average over :data:`~granular_jax.protocol.DETECT_WINDOW_S` is a
  trailing ``fix ave/time ... ave window M`` and ``fix halt`` ends a ramp when it crosses
  the threshold or |theta| passes :data:`~granular_jax.protocol.THETA_LIMIT_DEG`;
- history: a LAMMPS data file cannot carry contact springs, so a run starts with fresh
  springs (s = 0; ``fresh_springs`` in export.json): :func:`fresh_springs` gives our engine
  the same start (studies/lammps_engine/README.md: what that costs);
- a stop ramp's pre-flow is a fixed ``preflow_s`` at theta0 (no steadiness test inside
  LAMMPS): import runs the steadiness test of ``dem run`` on it and records its drift.

Restart files: ``restart.*`` every ``restart_every`` steps and ``final.restart``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from .._checks import check_choice, check_nonnegative, check_positive
from ..io import atomic_write, write_json
from ..params import Material
from ..protocol import DETECT_WINDOW_S, START_U_T, STOP_U_DEM, THETA_LIMIT_DEG, Protocol, first_detection
from ..tables import read_json, write_result, write_timeseries
from .errors import NotSteadyError
from .files import load_sim, write_profiles
from .flowcurve import check_grid, write_angles, write_tables
from .measure import (
    STEADY_TOL,
    SURFACE_BIN,
    SURFACE_DEPTH,
    U_FLOW,
    Z_BASE,
    add_sums,
    bulk,
    profile_sums_jit,
    profiles,
    steady_stats,
)
from .neighbors import History, capacities
from .prepare import check_geometry, prepare_packings
from .settings import Settings
from .sim import new_sim
from .system import Chute, Law, Units

EXTRA = "granular-jax[lammps]"
PAIR_STYLES = ("granular", "hooke")
DATA = "data.lmp"
INPUT = "in.lmp"
EXPORT = "export.json"
SERIES = "series_{stage}.txt"
SERIES_COLUMNS = ("step", "t", "theta", "u_top", "u_window", "ke", "erot", "z_max", "n_contacts")


class LammpsError(RuntimeError):
    """LAMMPS ended with an error; the message carries its ERROR line."""


# ---------------------------------------------------------------------------------- executables


def executable(name: str = "lmp", package: str = "lammps") -> str:
    """Path of ``lmp`` (or ``mpiexec``): on PATH or next to the Python executable. Raises
    ModuleNotFoundError naming the package (the CLI turns it into exit 2) and the extra."""
    found = shutil.which(name) or shutil.which(name, path=os.path.dirname(sys.executable))
    if found is None:
        raise ModuleNotFoundError(f"{name} not found: LAMMPS runs need the optional extra, pip install "
                                  f"'{EXTRA}' (the lammps and mpich wheels)", name=package)
    return found


# ---------------------------------------------------------------------------------- export


def _single(sim):
    if sim.batched:
        raise ValueError("lammps export takes a single system (one packing), not a batch")
    return sim


def fresh_springs(sim):
    """The single Sim ``sim`` with every tangential spring zeroed (grain-grain ``shear`` and
    base ``bshear``; positions, velocities, spins, tables and step unchanged) and its t = 0
    forces re-evaluated with them: the state an export starts LAMMPS from (a data file
    carries no contact history), for running our engine beside it (benchmarks/bench_lammps.py
    ``--case fresh`` measures what the lost springs cost)."""


    _single(sim)
    st, c = sim.state, sim.state.contacts
    hist = History(c.nbrs.idx, jnp.zeros_like(c.shear), c.bi, c.bk, jnp.zeros_like(c.bshear))
    out = new_sim(st.pos, st.vel, st.omega, sim.chute, sim.law, sim.protocol, sim.units, skin=sim.skin,
                  block_steps=sim.block_steps, blocks_per_chunk=sim.blocks_per_chunk, schedule=sim.schedule,
                  history=hist, step=int(np.asarray(st.step)), max_block_steps=sim.max_block_steps,
                  min_capacity=capacities(c), exact_capacity=True)
    out.open_end = sim.open_end
    return out


def write_data(path: str, sim) -> None:
    """LAMMPS data file (``atom_style sphere``, internal units) of a single-system Sim:
    ids 1..N in our order (the base first, type 2; mobile grains type 1), diameter, density 1,
    x, y = our z; velocities (vx, vy = our vz) and angular velocity (0, 0, -omega)."""
    _single(sim)
    ch = sim.chute
    pos = np.asarray(sim.state.pos, np.float64)
    vel = np.asarray(sim.state.vel, np.float64)
    om = np.asarray(sim.state.omega, np.float64)
    d = 2.0 * np.asarray(ch.radius, np.float64)
    n = pos.shape[0]
    ylo = min(0.0, float(np.min(pos[:, 1] - d / 2))) - 1.0
    yhi = max(float(ch.lz), float(np.max(pos[:, 1] + d / 2)) + 1.0)
    lines = ["granular_jax chute (units lj = d, sqrt(d/g), rho d^3; x downslope, y normal to the base)", "",
             f"{n} atoms", "2 atom types", "", f"0 {_num(ch.lx)} xlo xhi", f"{_num(ylo)} {_num(yhi)} ylo yhi",
             "-0.5 0.5 zlo zhi", "", "Atoms # sphere", ""]
    for i in range(n):
        t = 2 if i < ch.n_base else 1
        lines.append(f"{i + 1} {t} {_num(d[i])} 1.0 {_num(pos[i, 0])} {_num(pos[i, 1])} 0.0")
    lines += ["", "Velocities", ""]
    for i in range(n):
        lines.append(f"{i + 1} {_num(vel[i, 0])} {_num(vel[i, 1])} 0.0 0.0 0.0 {_num(-om[i])}")


    def w(tmp):
        with open(tmp, "w") as f:
            f.write("\n".join(lines) + "\n")
    atomic_write(path, w)


def _num(x) -> str:
    return repr(float(x))


def _header(sim, pair: str = "hooke", skin: float | None = None, read: str | None = None) -> list[str]:
    """The system part of a script: units, box and grains (``read_data`` of :data:`DATA`, or
    ``read_restart`` of ``read``: positions, velocities and the contact springs, which LAMMPS
    keeps in restart files), groups, neighbour lists, contact law, integrator, and the
    computes of u_top (our surface definition), kinetic energies and contacts."""
    check_choice("pair", pair, PAIR_STYLES)
    law, ch = sim.law, sim.chute
    dt = float(np.asarray(law.dt))
    nb = max(1, int(round(ch.lx / SURFACE_BIN)))
    skin = float(sim.skin if skin is None else skin)
    kn, kt, gn, mu = (float(np.asarray(getattr(law, k))) for k in ("k_n", "k_t", "gamma_n", "mu_p"))
    if float(np.asarray(law.gamma_t)) != 0.0:
        raise ValueError("lammps export: gamma_t must be 0 (Appendix A); got "
                         f"{float(np.asarray(law.gamma_t)):g}")
    if pair == "granular":
        pair_lines = ["pair_style granular",
                      f"pair_coeff * * hooke {_num(kn)} {_num(gn)} tangential linear_history {_num(kt)} 0.0 "
                      f"{_num(mu)} damping mass_velocity"]
    else:
        pair_lines = [f"pair_style gran/hooke/history {_num(kn)} {_num(kt)} {_num(gn)} 0.0 {_num(mu)} 0",
                      "pair_coeff * *"]
    if read is not None:  # the restart holds the box, grains, springs, pair style and groups
        start = ["processors * 1 1", f"read_restart {read}"]
        pair_lines = []
    else:  # MPI: slabs along the flow (x); a split in z would cut the layer
        start = ["atom_style sphere", "boundary p m p", "processors * 1 1", f"read_data {DATA}"]
    return ["units lj", "dimension 2", *start[:-1], "comm_modify vel yes", *start[-1:],
            "group mobile type 1", "group base type 2",
            f"neighbor {_num(skin)} bin", "neigh_modify delay 0 every 1 check yes exclude type 2 2", *pair_lines,
            f"timestep {_num(dt)}",
            "fix freeze base freeze", "fix integrate mobile nve/sphere", "fix twod all enforce2d",
            # theta(t) of the current stage: t = step dt (the step counter restarts at each stage)
            f"variable t equal step*{_num(dt)}",
            "compute ke mobile ke", "compute erot mobile erotate/sphere", "compute zmax mobile reduce max y",
            "compute nc all contact/atom", "compute ncsum all reduce sum c_nc",
            "variable ncontacts equal c_ncsum/2",
            # u_top: x bins, the local top, surface grains, mean over occupied bins
            "variable top atom y+radius",
            f"compute xbin mobile chunk/atom bin/1d x 0.0 {_num(ch.lx / nb)} units box pbc yes nchunk once "
            f"bound x 0.0 {_num(ch.lx)}",
            "compute topc mobile reduce/chunk xbin max v_top",
            "compute topa mobile chunk/spread/atom xbin c_topc",
            f"variable surf atom v_top>=(c_topa-{_num(SURFACE_DEPTH)})",
            "variable svx atom v_surf*vx",
            "compute bnum mobile reduce/chunk xbin sum v_svx", "compute bcnt mobile reduce/chunk xbin sum v_surf",
            # (this LAMMPS cannot nest vector-style variables: an empty bin has num = 0, so ubin = 0 there)
            "variable ubin vector c_bnum/(c_bcnt+(c_bcnt==0))", "variable occ vector c_bcnt>0",
            "variable usum equal sum(v_ubin)", "variable nocc equal sum(v_occ)",
            "variable utop equal v_usum/(v_nocc+(v_nocc==0))"]


def _stage(name: str, theta0: float, theta_dot: float, steps: int, *, dt: float, sample_every: int, m_window: int,
           detect: tuple | None = None, steady: dict | None = None, trace_every: int = 0,
           snapshot: tuple | None = None, restart_every: int = 0, after=()) -> list[str]:
    """One stage: theta = theta0 + theta_dot t [rad, rad per internal time unit] for at most
    ``steps`` steps, u_top sampled every ``sample_every`` steps into ``series_<name>.txt``
    with its trailing mean over ``m_window`` samples. ``detect`` = (u_threshold [internal],
    is_stop): ``fix halt`` at the detection or past THETA_LIMIT_DEG. ``steady``: halt when
    the steadiness test of :func:`granular_jax.dem.steady.trailing_steady` passes, evaluated
    inside LAMMPS every ``check`` steps from trailing means (dict m = window samples, tol,
    u_flow [internal], t_min [internal time], check [steps]). ``snapshot`` = (every, first,
    atoms file stem, contacts file stem); ``restart_every``: ``restart_<name>.*`` files."""
    out = [f"# ---- stage {name}", "reset_timestep 0",
           f"variable theta equal {_num(theta0)}+{_num(theta_dot)}*v_t",
           "variable gx equal sin(v_theta)", "variable gy equal -cos(v_theta)",
           "fix grav mobile gravity 1.0 vector v_gx v_gy 0.0",
           "thermo_style custom step v_t v_theta v_utop c_ke", "thermo_modify norm no flush yes",
           f"thermo {max(sample_every, 1000)}",
           f"fix uwin all ave/time {sample_every} 1 {sample_every} v_utop ave window {m_window}",
           f"fix series all ave/time {sample_every} 1 {sample_every} v_t v_theta v_utop f_uwin c_ke c_erot "
           f"c_zmax v_ncontacts file {SERIES.format(stage=name)} format \" %.17g\""]
    fixes = ["grav", "uwin", "series"]
    dumps = []
    if restart_every > 0:
        out.append(f"restart {int(restart_every)} restart_{name}.*")
    if detect is not None:
        thr, is_stop = detect
        cond = f"f_uwin<={_num(thr)}" if is_stop else f"f_uwin>={_num(thr)}"
        out += [f"variable done equal ({cond})||(abs(v_theta)>{_num(math.radians(THETA_LIMIT_DEG))})",
                f"fix halt all halt {sample_every} v_done > 0.5 error continue"]
        fixes.append("halt")
    if steady is not None:
        m = max(2, int(steady["m"]))
        h, q = m // 2, max(1, m // 4)
        se = sample_every
        out += [f"fix sw{k} all ave/time {se} 1 {se} v_utop ave window {w}"
                for k, w in (("w", m), ("h", h), ("q", q), ("p", 2 * m))]
        out += [f"variable sfirst equal ({m}*f_sww-{h}*f_swh)/{m - h}",  # mean of the first half of the window
                "variable sprev equal 2*f_swp-f_sww",  # mean of the window before it
                "variable sden equal ternary(abs(f_sww)>1e-12,abs(f_sww),1e-12)",
                f"variable sok equal (abs(f_swh-v_sfirst)/v_sden<{_num(steady['tol'])})&&"
                f"(abs(f_sww-v_sprev)/v_sden<{_num(steady['tol'])})&&(f_swq>{_num(steady['u_flow'])})&&"
                f"(v_t>={_num(steady['t_min'])})",
                f"fix shalt all halt {int(steady['check'])} v_sok > 0.5 error continue"]
        fixes += ["sww", "swh", "swq", "swp", "shalt"]
    if trace_every > 0:
        out += _dumps("trace", "contacts", trace_every, 0)
        dumps += ["trace", "contacts"]
    if snapshot is not None:
        every, first, a, c = snapshot
        out += _dumps(a, c, every, first)
        dumps += [a, c]
    out += [f"run {int(steps)}"]
    out += [f"unfix {f}" for f in fixes] + [f"undump {x}" for x in dumps]
    if restart_every > 0:
        out.append("restart 0")
    return out + list(after)


def _window_samples(window_s: float, sample_every: int, dt_s: float) -> int:
    """The samples within (t - window_s, t], as protocol.running_mean averages."""
    return max(1, int(math.ceil(float(window_s) / (sample_every * dt_s) - 1e-9)))


def input_script(sim, protocol: Protocol, duration_s: float, *, preflow_s: float = 0.0,
                 window_s: float = DETECT_WINDOW_S, sample_every: int = 100, pair: str = "hooke",
                 restart_every: int = 0, trace_every: int = 0, snapshot_every: int = 0, snapshot_from_s: float = 0.0,
                 skin: float | None = None) -> str:
    """The LAMMPS input script of a run (see the module docstring for the mapping).

    Stages: ``preflow`` (stop ramps with preflow_s > 0: theta0 for preflow_s) then ``run``
    (at most duration_s; ramps end at detection or past THETA_LIMIT_DEG by ``fix halt``).
    Every ``sample_every`` steps the row step, t, theta [rad], u_top, its trailing mean over
    window_s, translational and rotational kinetic energy, the highest mobile centre and the
    number of contacts (internal units) goes to ``series_<stage>.txt``. ``trace_every``:
    per-atom (x, y, v, omega, f) and per-contact dumps (``trace.dump``, ``contacts.dump``)
    every that many steps (trajectory checks); ``snapshot_every``: the same dumps for the
    profiles of a steady run from ``snapshot_from_s`` on (``snap.dump``, ``snapc.dump``).
    ``restart_every``: restart files ``restart_<stage>.<step>`` (positions, velocities and
    springs) every that many steps of a stage, and ``final.restart`` at the end.
    """
    _single(sim)
    check_choice("pair", pair, PAIR_STYLES)
    law, units = sim.law, sim.units
    p = {k: float(np.asarray(getattr(protocol, k)).reshape(-1)[0]) for k in ("theta0", "theta_dot", "u_threshold",
                                                                         "is_stop")}
    dt = float(np.asarray(law.dt))
    kind = protocol.columns()["protocol"]
    n_run = int(math.ceil(float(duration_s) / (dt * units.time) - 1e-9))
    n_pre = int(math.ceil(float(preflow_s) / (dt * units.time) - 1e-9)) if kind == "stop" else 0
    sample_every = max(1, int(sample_every))
    m_window = _window_samples(window_s, sample_every, dt * units.time)
    tu = units.time
    L = [f"# granular_jax -> LAMMPS: {kind} run, theta0 = {math.degrees(p['theta0']):.6g} deg, "
         f"rate = {math.degrees(abs(p['theta_dot'])):.6g} deg/s, {n_pre} pre-flow + at most {n_run} steps",
         *_header(sim, pair, skin)]
    kw = dict(dt=dt, sample_every=sample_every, m_window=m_window, restart_every=restart_every)
    if n_pre > 0:
        L += _stage("preflow", p["theta0"], 0.0, n_pre, **kw)
    snap = None
    if snapshot_every > 0:
        first = int(math.ceil(float(snapshot_from_s) / (dt * tu) / snapshot_every)) * snapshot_every
        snap = (snapshot_every, first, "snap", "snapc")
    detect = (p["u_threshold"] / units.velocity, p["is_stop"] > 0.5) if kind != "steady" else None
    L += _stage("run", p["theta0"], p["theta_dot"] * tu, n_run, detect=detect, trace_every=trace_every,
                snapshot=snap, **kw)
    L += ["write_restart final.restart", 'print "granular_jax: done at step $(step)"']
    return "\n".join(L) + "\n"


def _dumps(atoms: str, contacts: str, every: int, first: int) -> list[str]:
    """Per-atom and per-contact dumps every ``every`` steps from step ``first`` on (full precision)."""
    lines = ["compute pl_%s all pair/local p1 p2 p3 p4 cutoff radius" % atoms,
              "compute pi_%s all property/local patom1 patom2 cutoff radius" % atoms,
              f"dump {atoms} all custom {every} {atoms}.dump id x y vx vy omegaz fx fy tqz",
              f"dump_modify {atoms} sort id format float %.17g first yes" + (f" delay {first}" if first else ""),
              f"dump {contacts} all local {every} {contacts}.dump c_pi_{atoms}[1] c_pi_{atoms}[2] c_pl_{atoms}[1] "
              f"c_pl_{atoms}[2] c_pl_{atoms}[4]",
              f"dump_modify {contacts} format float %.17g first yes" + (f" delay {first}" if first else "")]
    return lines


def export(sim_or_path, out: str, protocol: Protocol, duration_s: float, *, preflow_s: float = 0.0,
           window_s: float = DETECT_WINDOW_S, sample_every: int = 100, pair: str = "hooke",
           stiffness_scale: float | None = None, dt_over_tcol: float | None = None, restart_every: int = 0,
           trace_every: int = 0, profile_snapshots: int = 50, meta: dict | None = None) -> dict:
    """Write ``out/data.lmp``, ``out/in.lmp`` and ``out/export.json`` for one run.

    sim_or_path: a packing / checkpoint .npz (:func:`granular_jax.dem.files.load_sim`, float64,
    with the packing's law unless ``stiffness_scale`` / ``dt_over_tcol``) or a single Sim.
    protocol: the run's :class:`~granular_jax.protocol.Protocol` (start / stop / constant);
    duration_s [s]: the run (ramps at most); preflow_s [s]: a stop ramp first flows this long
    at theta0. ``profile_snapshots``: a steady run dumps this many snapshots over its second
    half (the window of ``dem run``) for ``profiles.csv``. Returns the export description
    (also in export.json): the law, units, protocol columns, step counts, grain counts.
    Contact springs start fresh (LAMMPS data files carry no history).
    """
    check_positive("duration", duration_s, "s")
    check_nonnegative("preflow", preflow_s, "s")
    check_positive("window", window_s, "s")
    check_choice("pair", pair, PAIR_STYLES)
    if int(sample_every) < 1:
        raise ValueError(f"sample-every must be >= 1 step, got {sample_every}")
    meta = dict(meta or {})
    if isinstance(sim_or_path, (str, os.PathLike)):

        sim, pmeta, _ = load_sim(str(sim_or_path), dtype=jnp.float64, protocol=protocol,
                                 stiffness_scale=stiffness_scale, dt_over_tcol=dt_over_tcol)
        meta = dict(pmeta, **meta)
        meta.pop("capacities", None)
        if stiffness_scale is not None:
            meta["stiffness_scale"] = float(stiffness_scale)
        if dt_over_tcol is not None:
            meta["dt_over_tcol"] = float(dt_over_tcol)
        meta["packing"] = str(sim_or_path)
    else:
        sim = _single(sim_or_path)
    os.makedirs(out, exist_ok=True)
    kind = protocol.columns()["protocol"]
    dt_s = float(np.asarray(sim.law.dt)) * sim.units.time
    n_run = int(math.ceil(float(duration_s) / dt_s - 1e-9))
    snap_every = max(1, n_run // (2 * int(profile_snapshots))) if kind == "steady" and profile_snapshots > 0 else 0
    write_data(os.path.join(out, DATA), sim)
    script = input_script(sim, protocol, duration_s, preflow_s=preflow_s, window_s=window_s,
                          sample_every=sample_every, pair=pair, restart_every=restart_every, trace_every=trace_every,
                          snapshot_every=snap_every, snapshot_from_s=0.5 * float(duration_s))

    def w(tmp):
        with open(tmp, "w") as f:
            f.write(script)
    atomic_write(os.path.join(out, INPUT), w)
    desc = _describe(sim, protocol, duration_s, preflow_s=preflow_s if kind == "stop" else 0.0, window_s=window_s,
                     sample_every=sample_every, pair=pair, steps_run=n_run, trace_every=trace_every,
                     snapshot_every=snap_every, meta=meta)
    write_json(os.path.join(out, EXPORT), desc)
    return desc


def _describe(sim, protocol: Protocol, duration_s: float, *, preflow_s: float, window_s: float, sample_every: int,
              pair: str, steps_run: int, trace_every: int = 0, snapshot_every: int = 0, meta: dict | None = None,
              **more) -> dict:
    """The export description (export.json): what ``run`` and ``import_run`` read."""
    law = {k: float(np.asarray(getattr(sim.law, k))) for k in ("k_n", "k_t", "gamma_n", "gamma_t", "mu_p", "dt")}
    return dict(format="granular_jax.lammps/1", protocol=protocol.columns(),
                protocol_leaves={k: float(np.asarray(getattr(protocol, k)).reshape(-1)[0])
                                 for k in ("theta0", "theta_dot", "u_threshold", "is_stop", "hold")},
                duration_s=float(duration_s), preflow_s=float(preflow_s),
                window_s=float(window_s), sample_every=int(sample_every), pair=pair, law=law,
                units=dict(length=sim.units.length, time=sim.units.time, mass=sim.units.mass),
                n=sim.chute.n, n_base=sim.chute.n_base, lx=sim.chute.lx, lz=sim.chute.lz,
                diameter=[float(x) for x in 2 * np.asarray(sim.chute.radius)],
                steps_run=int(steps_run), trace_every=int(trace_every), snapshot_every=int(snapshot_every),
                fresh_springs=True, packing_meta=dict(meta or {}), **more)


# ---------------------------------------------------------------------------------- run


_STEP = re.compile(r"^\s*(\d+)\s+[-+0-9.eE]+")


def run(directory: str, np_: int = 1, *, progress: bool = True, omp_threads: int = 1, extra_args=(),
        input: str = INPUT) -> str:
    """Run ``lmp -in in.lmp`` in ``directory`` (``mpiexec -n np_`` for np_ > 1), with a tqdm
    bar over the exported steps read from the thermo lines; returns the log path. Raises
    :class:`LammpsError` with LAMMPS's ERROR line if it fails."""

    desc = read_json(os.path.join(directory, EXPORT), what="lammps run")
    if int(np_) < 1:
        raise ValueError(f"np must be >= 1, got {np_}")
    lmp = executable("lmp", "lammps")
    log = "log.lammps" if input == INPUT else f"log.{os.path.splitext(input)[0]}.lammps"
    cmd = [lmp, "-in", input, "-log", log, "-nocite"] + list(extra_args)
    if int(np_) > 1:
        cmd = [executable("mpiexec", "mpich"), "-n", str(int(np_))] + cmd
    env = dict(os.environ, OMP_NUM_THREADS=str(int(omp_threads)))
    total = int(desc["steps_run"]) + int(round(desc["preflow_s"] / (desc["law"]["dt"] * desc["units"]["time"])))
    bar = tqdm(total=total, unit="step", disable=not progress, file=sys.stderr, desc="lammps")
    tail, done, offset, last = [], 0, 0, 0
    with subprocess.Popen(cmd, cwd=directory, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=env) as proc:
        for line in proc.stdout:
            tail = (tail + [line.rstrip()])[-40:]
            if line.startswith("Step"):
                offset, last = done, 0
            m = _STEP.match(line)
            if m:
                step = int(m.group(1))
                if step >= last:
                    bar.update(offset + step - done)
                    done, last = offset + step, step
        rc = proc.wait()
    bar.close()
    if rc != 0 or not any("granular_jax: done" in t for t in tail):
        err = next((t for t in tail if t.startswith("ERROR")), tail[-1] if tail else f"exit status {rc}")
        raise LammpsError(f"LAMMPS failed in {directory!r}: {err}")
    return os.path.join(directory, log)


# ---------------------------------------------------------------------------------- import


def read_series(path: str) -> dict:
    """A ``series_<stage>.txt`` (fix ave/time file) as columns :data:`SERIES_COLUMNS`
    (internal units, theta in rad)."""
    a = np.loadtxt(path, comments="#", ndmin=2)
    return {k: a[:, i] for i, k in enumerate(SERIES_COLUMNS)}


def read_dump(path: str):
    """Frames of a LAMMPS text dump (custom or local): list of (step, columns dict)."""
    frames = []
    with open(path) as f:
        lines = f.read().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("ITEM: TIMESTEP"):
            step = int(lines[i + 1])
            n = int(lines[i + 3])
            j = i + 4
            while not lines[j].startswith("ITEM: ATOMS") and not lines[j].startswith("ITEM: ENTRIES"):
                j += 1
            names = lines[j].split()[2:]
            rows = np.array([r.split() for r in lines[j + 1:j + 1 + n]], float).reshape(n, len(names))
            frames.append((step, {k: rows[:, c] for c, k in enumerate(names)}))
            i = j + 1 + n
        else:
            i += 1
    return frames


def series_si(desc: dict, s: dict) -> dict:
    """The columns of :data:`granular_jax.tables.TIMESERIES` from a LAMMPS series (SI);
    n_sliding is not measured inside LAMMPS (NaN)."""
    u = desc["units"]
    v = u["length"] / u["time"]
    e = u["mass"] * v**2
    return dict(t_s=s["t"] * u["time"], theta_deg=np.rad2deg(s["theta"]), u_top_m_s=s["u_top"] * v,
                ke_j=(s["ke"] + s["erot"]) * e, n_sliding=np.full_like(s["t"], np.nan),
                z_max_m=s["z_max"] * u["length"])


def frames_to_state(desc: dict, atoms: dict, contacts: dict | None):
    """(pos (N, 2), vel (N, 2), omega (N,), pairs) in our frame and internal units from one
    dump frame; ``pairs`` = (i, j, f_t) 0-based with our tangential force f_t on i (tau =
    (n_z, -n_x), n from i to j): f_t = F_s . tau with F_s LAMMPS's tangential force on i."""
    order = np.argsort(atoms["id"])
    pos = np.stack([atoms["x"][order], atoms["y"][order]], 1)
    lx = desc["lx"]
    pos[:, 0] = np.mod(pos[:, 0], lx)
    vel = np.stack([atoms["vx"][order], atoms["vy"][order]], 1)
    omega = -atoms["omegaz"][order]
    if contacts is None:
        return pos, vel, omega, None
    keys = list(contacts)
    i = contacts[keys[0]].astype(int) - 1
    j = contacts[keys[1]].astype(int) - 1
    fsx, fsy = contacts[keys[2]], contacts[keys[3]]
    dx = pos[j, 0] - pos[i, 0]
    dx -= lx * np.round(dx / lx)
    dz = pos[j, 1] - pos[i, 1]
    r = np.hypot(dx, dz)
    nx, nz = dx / r, dz / r
    ft = fsx * nz - fsy * nx
    return pos, vel, omega, (i, j, ft)


def sim_from_frame(desc: dict, atoms: dict, contacts: dict, protocol: Protocol | None = None, min_capacity=None,
                   pad: tuple[int, int] | None = None):
    """A single-system Sim (float64) at a LAMMPS dump frame, its springs set from LAMMPS's
    tangential forces (s = f_t / k_t), so that :mod:`granular_jax.dem.measure` evaluates
    LAMMPS's state with the same contact law (the measurement of ``dem run``). ``pad`` =
    (slots per grain, base pairs): the stored history padded to these shapes (pad index N),
    so that frames of one run share one compilation of the table build."""


    pos, vel, om, (i, j, ft) = frames_to_state(desc, atoms, contacts)
    nb, n = desc["n_base"], desc["n"]
    chute = Chute.build(np.asarray(desc["diameter"]), nb, desc["lx"], desc["lz"], jnp.float64)
    law = Law(**{k: jnp.asarray(v, jnp.float64) for k, v in desc["law"].items()})
    u = desc["units"]
    units = Units(length=u["length"], time=u["time"], mass=u["mass"])
    s = ft / desc["law"]["k_t"]
    # grain-grain pairs: both directions of the full layout; a pair (i, j) has f_t on i and
    # the same f_t on j (torque R_j f_t), so the spring s is symmetric
    gg = (i >= nb) & (j >= nb)
    ii = np.concatenate([i[gg], j[gg]])
    jj = np.concatenate([j[gg], i[gg]])
    ss = np.concatenate([s[gg], s[gg]])
    k = max(1, int(np.max(np.bincount(ii, minlength=n))) if ii.size else 1)
    if pad is not None:
        k = max(k, int(pad[0]))
    idx = np.full((n, k), n, np.int32)
    sh = np.zeros((n, k))
    fill = np.zeros(n, int)
    for a, b, v in zip(ii, jj, ss):
        idx[a, fill[a]] = b
        sh[a, fill[a]] = v
        fill[a] += 1
    # grain-base pairs: (mobile, base); the f_t on the mobile grain with n from it to the base
    gb = (i >= nb) ^ (j >= nb)
    mob = np.where(i[gb] >= nb, i[gb], j[gb])
    base = np.where(i[gb] >= nb, j[gb], i[gb])
    sb = s[gb]  # f_t is symmetric under i <-> j (F and tau both change sign)
    if pad is not None and mob.size < int(pad[1]):
        extra = int(pad[1]) - mob.size
        mob, base = np.concatenate([mob, np.full(extra, n)]), np.concatenate([base, np.full(extra, n)])
        sb = np.concatenate([sb, np.zeros(extra)])
    hist = History(jnp.asarray(idx), jnp.asarray(sh), jnp.asarray(mob, jnp.int32), jnp.asarray(base, jnp.int32),
                   jnp.asarray(sb))
    protocol = Protocol.constant(math.degrees(desc["protocol_leaves"]["theta0"])) if protocol is None else protocol
    return new_sim(jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(om), chute, law, protocol, units, history=hist,
                   min_capacity=min_capacity)


def _profiles(directory: str, desc: dict, theta: float, atoms_file: str = "snap.dump",
              contacts_file: str = "snapc.dump", dz: float = 1.0):
    """Profiles of a steady LAMMPS run from its snapshots, by :mod:`granular_jax.dem.measure`."""

    atoms = read_dump(os.path.join(directory, atoms_file))
    cons = dict(read_dump(os.path.join(directory, contacts_file)))
    sums = None
    nbin = int(math.ceil((desc["lz"] - 3.0) / dz))
    edges = jnp.asarray(np.arange(nbin + 1) * dz, jnp.float64)  # the bins of steady.steady_measure

    # one set of table shapes for every snapshot (one compilation): the stored history padded
    # to the most slots / base pairs of any frame, the tables to twice the first frame's
    frames = [(step, a) for step, a in atoms if step in cons]
    nb, n = desc["n_base"], desc["n"]
    kmax, pmax = 1, 1
    for step, _ in frames:
        c = cons[step]
        keys = list(c)
        i, j = c[keys[0]].astype(int) - 1, c[keys[1]].astype(int) - 1
        gg = (i >= nb) & (j >= nb)
        cnt = np.bincount(np.concatenate([i[gg], j[gg]]), minlength=n)
        kmax = max(kmax, int(cnt.max()) if cnt.size else 1)
        pmax = max(pmax, int(np.sum((i >= nb) ^ (j >= nb))))
    pad = (kmax, pmax)
    caps = None
    for step, a in frames:
        sim = sim_from_frame(desc, a, cons[step], min_capacity=caps, pad=pad)
        if caps is None:
            k, p, c, w = capacities(sim.state.contacts)
            caps = (2 * k, max(p + 8, pmax), 2 * c, w + 2)
            sim = sim_from_frame(desc, a, cons[step], min_capacity=caps, pad=pad)
        sums = add_sums(sums, profile_sums_jit(sim.state, sim.chute, sim.law, edges))
    if sums is None:
        return None
    sums = jax.device_get(sums)
    mass = np.asarray(sums.mass)
    occupied = np.nonzero(mass > 1e-9 * mass.max())[0]
    keep = min(nbin, (occupied[-1] + 2) if occupied.size else 1)
    pr = profiles(sums, np.asarray(edges), desc["lx"], theta)
    return {k: v[:keep] for k, v in pr.items()}


def import_run(directory: str, out: str, *, steady_tol=STEADY_TOL, u_flow=U_FLOW, steady_window_s: float = 1.0) -> dict:
    """Write ``out/timeseries.csv``, ``out/result.json`` (and ``out/profiles.csv`` for a
    steady run) from a finished LAMMPS run directory, as ``dem run`` does; returns the result.

    Ramps: theta_start_deg / theta_stop_deg at the first sample whose trailing-window u_top
    crosses the threshold (:func:`granular_jax.protocol.first_detection` on LAMMPS's own
    u_top samples, the rule of ``dem run``); steady runs: the statistics of
    :func:`granular_jax.dem.measure.steady_stats` over the second half of the run and the
    profiles of its snapshots; stop ramps: the steadiness of the pre-flow (drift over its
    trailing ``steady_window_s``) as ramp_start_u_top_m_s / preflow_drift."""

    desc = read_json(os.path.join(directory, EXPORT), what="lammps import")
    path = os.path.join(directory, SERIES.format(stage="run"))
    if not os.path.isfile(path):
        raise ValueError(f"lammps import: {directory!r} has no {os.path.basename(path)} (was it run?)")
    s = read_series(path)
    if s["t"].size < 2:
        raise ValueError(f"lammps import: {path} has fewer than 2 samples")
    ts = series_si(desc, s)
    kind = desc["protocol"]["protocol"]
    pl = desc["protocol_leaves"]
    protocol = Protocol(**{k: np.float64(v) for k, v in pl.items()})
    u = desc["units"]
    units = Units(length=u["length"], time=u["time"], mass=u["mass"])
    pm = desc.get("packing_meta", {})
    params = dict(engine="lammps", protocol=kind, rate_deg_s=desc["protocol"]["rate_deg_s"],
                  threshold_m_s=desc["protocol"]["u_t_m_s"], angle_deg=desc["protocol"]["theta0_deg"],
                  duration_s=desc["duration_s"], preflow_s=desc["preflow_s"], window_s=desc["window_s"],
                  packing=pm.get("packing"), stiffness_scale=pm.get("stiffness_scale"),
                  dt_over_tcol=pm.get("dt_over_tcol"), pair=desc["pair"], lammps_dir=os.path.abspath(directory))
    res = dict(parameters=params, packing_meta=pm, fresh_springs=True)
    stages = ["run"] if kind != "stop" or desc["preflow_s"] <= 0 else ["preflow", "ramp"]
    if kind == "stop" and desc["preflow_s"] > 0:
        pre = series_si(desc, read_series(os.path.join(directory, SERIES.format(stage="preflow"))))
        t = pre["t_s"]
        i0 = int(np.searchsorted(t, t[-1] - steady_window_s, side="left"))
        st = steady_stats(pre["u_top_m_s"][i0:], steady_tol, u_flow)
        res.update(ramp_start_u_top_m_s=float(st["u_top_m_s"]), preflow_s_used=float(t[-1]),
                   preflow_drift=float(st["drift"]), preflow_steady=bool(st["steady"]),
                   preflow_window_s=steady_window_s)
    profiles = None
    if kind == "steady":
        stages = ["steady"]
        t = ts["t_s"]
        i0 = int(np.searchsorted(t, 0.5 * desc["duration_s"] * (1 + 1e-12), side="left"))
        st = steady_stats(ts["u_top_m_s"][i0:], steady_tol, u_flow)
        res.update({k: (bool(v) if isinstance(v, np.bool_) else float(v)) for k, v in st.items()})
        res["window_s"] = (float(t[i0]), float(t[-1]))
        if desc.get("snapshot_every", 0) > 0 and os.path.isfile(os.path.join(directory, "snap.dump")):
            profiles = _profiles(directory, desc, float(pl["theta0"]))
    else:
        first, _ = first_detection(protocol, ts["t_s"], ts["u_top_m_s"], desc["window_s"])
        f = int(np.asarray(first).reshape(-1)[0])
        res[f"theta_{kind}_deg"] = float(ts["theta_deg"][f]) if f >= 0 else None
        res["detected"] = f >= 0
        res["t_detect_s"] = float(ts["t_s"][f]) if f >= 0 else None
        res["theta_limit_deg"] = THETA_LIMIT_DEG
    res["simulated_s"] = float(ts["t_s"][-1])
    res["stages"] = stages
    os.makedirs(out, exist_ok=True)
    if profiles is not None:
        write_profiles(os.path.join(out, "profiles.csv"), profiles, units)
    write_timeseries(os.path.join(out, "timeseries.csv"), ts)
    write_result(os.path.join(out, "result.json"), res)
    return res


def check_masses(directory: str) -> None:
    """Raise unless LAMMPS's masses are the 3D sphere masses (pi/6) d^3 of the export (a
    one-step ``run 0`` dump): the 2D mass convention of ``atom_style sphere`` is what makes
    the engines the same system."""
    lmp = executable("lmp", "lammps")
    script = (f"units lj\ndimension 2\natom_style sphere\nboundary p m p\ncomm_modify vel yes\nread_data {DATA}\n"
              "write_dump all custom masses.dump id mass radius modify sort id format float %.17g\n")
    with open(os.path.join(directory, "in.masses"), "w") as f:
        f.write(script)
    subprocess.run([lmp, "-in", "in.masses", "-log", "none", "-screen", "none"], cwd=directory, check=True)
    (_, a), = read_dump(os.path.join(directory, "masses.dump"))
    want = np.pi / 6 * (2 * a["radius"]) ** 3
    if not np.allclose(a["mass"], want, rtol=1e-14, atol=0):
        raise LammpsError("LAMMPS masses are not the 3D sphere masses (pi/6) d^3 of our DEM")


# ---------------------------------------------------------------------------------- campaigns
#
# ``granular-jax dem flow-curve / dem angles --engine lammps``: the campaigns of
# :mod:`granular_jax.dem.flowcurve` with the same packings (prepared by our engine,
# :func:`granular_jax.dem.prepare.prepare_packings`), angles, durations, windows, steadiness
# test and tables, the flows themselves on LAMMPS. Per packing, the ladder is one LAMMPS run
# (one stage per angle, highest first, each from the state of the one above, so the contact
# springs carry over between angles; only the first stage starts with fresh springs); stop
# ramps start from a restart file (state and springs) of a flow at the top angle that ran
# until the steadiness test passed inside LAMMPS; start ramps are ``export`` runs of the
# settled packings.


def _steps(sim, seconds: float) -> int:
    return int(math.ceil(float(seconds) / (float(np.asarray(sim.law.dt)) * sim.units.time) - 1e-9))


def _write_run_dir(directory: str, sim, lines: list[str], desc: dict, data: bool = True) -> None:

    os.makedirs(directory, exist_ok=True)
    if data:
        write_data(os.path.join(directory, DATA), sim)

    def w(tmp):
        with open(tmp, "w") as f:
            f.write("\n".join(lines + ['print "granular_jax: done at step $(step)"']) + "\n")
    atomic_write(os.path.join(directory, INPUT), w)
    write_json(os.path.join(directory, EXPORT), desc)


def trailing_steady_series(t, u, window_s: float, steady_tol=STEADY_TOL, u_flow=U_FLOW) -> dict:
    """:func:`granular_jax.dem.steady.trailing_steady` on a recorded series (t [s], u_top
    [m/s]): steady_stats over the trailing window, drift_prev against the window before it,
    ``all_steady`` (steady and at least 2 windows recorded)."""
    t, u = np.asarray(t, float), np.asarray(u, float)
    i0 = int(np.searchsorted(t, t[-1] - float(window_s), side="left"))
    ip = int(np.searchsorted(t, t[-1] - 2 * float(window_s), side="left"))
    res = steady_stats(u[i0:], steady_tol, u_flow)
    prev = float(np.mean(u[ip:i0])) if i0 > ip else np.nan
    res["drift_prev"] = abs(float(res["u_top_m_s"]) - prev) / max(abs(float(res["u_top_m_s"])), 1e-12)
    res["steady"] = bool(res["steady"] and res["drift_prev"] < steady_tol)
    res["all_steady"] = bool(t[-1] >= 2 * float(window_s) * (1 - 1e-9) and res["steady"])
    return res


def ladder_run(sim, directory: str, angles_deg, st, *, keep_top: bool = False, sample_every: int = 100,
               profile_snapshots: int = 50, pair: str = "hooke", np_: int = 1, progress: bool = False) -> list[dict]:
    """One packing's descending angle ladder as one LAMMPS run in ``directory`` (stages
    ``a0``, ``a1``, ... from the highest angle; the first ``st.first_factor`` x
    ``st.duration_s``, the others ``st.duration_s``). Per stage, as
    :func:`granular_jax.dem.steady.steady_measure`: the samples after ``st.transient_fraction``
    of its time are the window (u_top statistics of
    :func:`granular_jax.dem.measure.steady_stats`), ``profile_snapshots`` snapshots over the
    window give the profiles (bins of ``st.dz``). ``keep_top``: ``top.restart`` after the
    first stage (for stop ramps). Returns per angle (descending) a dict of the statistics,
    ``profiles``, ``duration_s``, ``window_s`` and ``wall_s`` (the run's wall time / stages)."""

    angles = sorted((float(a) for a in angles_deg), reverse=True)
    sample_every = max(1, int(sample_every))
    dt_s = float(np.asarray(sim.law.dt)) * sim.units.time
    m_window = _window_samples(st.window_s, sample_every, dt_s)
    lines = [f"# granular_jax -> LAMMPS: angle ladder {', '.join(f'{a:g}' for a in angles)} deg",
             *_header(sim, pair)]
    stages, total = [], 0
    for j, a in enumerate(angles):
        dur = st.duration_s * (st.first_factor if j == 0 else 1.0)
        n = _steps(sim, dur)
        first = int(math.ceil(st.transient_fraction * n))
        every = max(1, (n - first) // max(1, int(profile_snapshots))) if profile_snapshots > 0 else 0
        snap = (every, int(math.ceil(max(first, 1) / every)) * every, f"snap_a{j}", f"snapc_a{j}") if every else None
        after = ["write_restart top.restart"] if (j == 0 and keep_top) else []
        lines += _stage(f"a{j}", math.radians(a), 0.0, n, dt=float(np.asarray(sim.law.dt)), sample_every=sample_every,
                        m_window=m_window, snapshot=snap, after=after)
        stages.append(dict(name=f"a{j}", angle_deg=a, duration_s=dur, steps=n, snapshots=snap is not None))
        total += n
    desc = _describe(sim, Protocol.constant(angles[0]), sum(x["duration_s"] for x in stages), preflow_s=0.0,
                     window_s=st.window_s, sample_every=sample_every, pair=pair, steps_run=total,
                     kind="ladder", stages=stages)
    _write_run_dir(directory, sim, lines, desc)
    t0 = time.perf_counter()
    run(directory, np_, progress=progress)
    wall = time.perf_counter() - t0
    desc = read_json(os.path.join(directory, EXPORT), what="lammps ladder")
    out = []
    for x in stages:
        ts = series_si(desc, read_series(os.path.join(directory, SERIES.format(stage=x["name"]))))
        t = ts["t_s"]
        t_window = st.transient_fraction * x["duration_s"]
        i0 = int(np.searchsorted(t, t_window * (1 + 1e-12), side="left"))
        res = {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
               for k, v in steady_stats(ts["u_top_m_s"][i0:], st.steady_tol, st.u_flow).items()}
        res.update(angle_deg=x["angle_deg"], duration_s=x["duration_s"], window_s=(float(t[i0]), float(t[-1])),
                   wall_s=wall / len(stages), profiles=None)
        if x["snapshots"]:
            res["profiles"] = _profiles(directory, desc, math.radians(x["angle_deg"]), f"snap_{x['name']}.dump",
                                        f"snapc_{x['name']}.dump", dz=st.dz)
        out.append(res)
    return out


def flow_curve(h_list, angles, st=None, out: str | None = None, *, work: str | None = None, np_: int = 1,
               progress: bool = True, log=None, keep: bool = False, packings: dict | None = None,
               sample_every: int = 100, profile_snapshots: int = 50, pair: str = "hooke"):
    """:func:`granular_jax.dem.flowcurve.flow_curve` on LAMMPS: the same packings (ours,
    prepared per h, or ``packings`` = {h: [single Sims]}), ladder, windows, rows and tables
    (runs.csv, local.csv, flowcurve.nc, settings.json in ``out``; the rows add ``engine`` =
    lammps and ``lammps_dir``). LAMMPS runs go to ``work`` (default ``out/lammps``), one
    directory per packing. Returns (runs, local[, kept]); ``kept`` = {h: (settled sims,
    top.restart paths, top angle)} for :func:`start_stop_angles`."""


    st = (st or Settings()).validate()
    h_list, angles = check_grid(h_list, angles)
    for h in h_list:
        check_geometry(h, st.lx)
    executable("lmp", "lammps")
    work = work or (os.path.join(out, "lammps") if out else tempfile.mkdtemp(prefix="gj_lammps_"))
    runs, local, kept = [], [], {}
    for h in h_list:
        sims = list(packings[h]) if packings and h in packings else prepare_packings(h, st, Material(), log=log)
        settled = [dataclasses.replace(s, series={}) for s in sims]
        per = []
        for i, sim in enumerate(settled):
            d = os.path.join(work, f"h{h:g}_p{i}", "ladder")
            per.append((d, ladder_run(sim, d, angles, st, keep_top=keep, sample_every=sample_every,
                                      profile_snapshots=profile_snapshots, pair=pair, np_=np_, progress=progress)))
        units = settled[0].units
        for j in range(len(angles)):
            for i, (d, res_list) in enumerate(per):
                res = res_list[j]
                a = res["angle_deg"]
                run_id = len(runs)
                pr = res["profiles"]
                bk = bulk(pr, st.margin, st.phi_min) if pr is not None else dict(
                    phi=np.nan, I=np.nan, mu=np.nan, n_bins=0, z_surface=np.nan, mask=np.zeros(0, bool))
                mu_minus_tan = float(bk["mu"] - np.tan(np.deg2rad(a)))
                runs.append(dict(run=run_id, angle_deg=a, h_over_d=float(h), d_m=units.length,
                                 u_top_m_s=res["u_top_m_s"], u_top_std_m_s=res["u_top_std_m_s"], phi=bk["phi"],
                                 steady=res["steady"], flowing=res["flowing"], drift=res["drift"],
                                 u_late_m_s=res["u_late_m_s"], I_mean=bk["I"], mu_mean=bk["mu"],
                                 mu_minus_tan=mu_minus_tan,
                                 steady_momentum=bool(res["steady"] and abs(mu_minus_tan) < st.momentum_tol),
                                 n_bulk_bins=bk["n_bins"], h_surface_over_d=bk["z_surface"] - Z_BASE, packing=i,
                                 duration_s=res["duration_s"], window_s=res["window_s"][1] - res["window_s"][0],
                                 lx_over_d=st.lx, stiffness_scale=st.stiffness_scale, wall_s=res["wall_s"],
                                 engine="lammps", lammps_dir=d))
                if res["flowing"] and pr is not None:
                    for k in np.flatnonzero(bk["mask"]):
                        local.append(dict(run=run_id, z_over_d=float(pr["z"][k] - Z_BASE), I=float(pr["I"][k]),
                                          mu=float(pr["mu"][k]), phi=float(pr["phi"][k]),
                                          shear_rate_1_s=float(pr["shear_rate"][k] / units.time),
                                          sigma_zz_pa=float(pr["sigma_zz"][k] * units.stress),
                                          u_m_s=float(pr["u"][k] * units.velocity), steady=res["steady"]))
        if keep:
            kept[h] = (settled, [os.path.join(d, "top.restart") for d, _ in per], max(angles))
        if out is not None:
            write_tables(out, runs, local, st)
    return (runs, local, kept) if keep else (runs, local)


def packings_for_angles(h_list, st=None, theta_top: float | None = None, log=None, packings: dict | None = None):
    """:func:`granular_jax.dem.flowcurve.packings_for_angles` for LAMMPS: the settled packings
    per h (ours); the flow at theta_top (``st.duration_s``, then until steady) runs in LAMMPS
    within :func:`start_stop_angles` (restart paths None)."""


    st = (st or Settings()).validate()
    theta_top = st.theta_top_deg if theta_top is None else float(theta_top)
    kept = {}
    for h in h_list:
        check_geometry(h, st.lx)
        sims = list(packings[h]) if packings and h in packings else prepare_packings(h, st, Material(), log=log)
        kept[h] = ([dataclasses.replace(s, series={}) for s in sims], [None] * len(sims), theta_top)
    return kept


def steady_top(sim, directory: str, theta_top: float, st, *, top_restart: str | None = None,
               sample_every: int = 100, pair: str = "hooke", np_: int = 1, progress: bool = False) -> dict:
    """The pre-flow of the stop ramps on LAMMPS, in ``directory``: from ``top_restart`` (the
    ladder's top angle) or from the settled packing flowed ``st.duration_s`` at theta_top
    (stage ``top``, as :func:`granular_jax.dem.flowcurve.packings_for_angles`), then stage
    ``preflow`` at theta_top until the steadiness test of
    :func:`granular_jax.dem.steady.flow_until_steady` passes (evaluated inside LAMMPS every
    1000 steps from trailing means over ``st.steady_window_s``; at least
    ``st.preflow_min_s``, at most ``st.preflow_s``), ``steady.restart`` at its end.
    ``st.steady_window_s = 0``: no pre-flow (u is the mean of the top stage's second half).
    Returns dict(restart, u [m/s], flowed_s, drift, drift_prev); raises
    :class:`granular_jax.dem.errors.NotSteadyError` as ours does."""
    sample_every = max(1, int(sample_every))
    dt = float(np.asarray(sim.law.dt))
    dt_s = dt * sim.units.time
    tu = sim.units.time
    kw = dict(dt=dt, sample_every=sample_every, m_window=_window_samples(st.window_s, sample_every, dt_s))
    lines = [f"# granular_jax -> LAMMPS: steady flow at {theta_top:g} deg before the stop ramps",
             *_header(sim, pair, read=None if top_restart is None else os.path.relpath(top_restart, directory))]
    total = 0
    if top_restart is None:
        n_top = _steps(sim, st.duration_s)
        lines += _stage("top", math.radians(theta_top), 0.0, n_top, **kw)
        total += n_top
    n_pre = _steps(sim, st.preflow_s) if st.steady_window_s else 0
    if n_pre:
        m = _window_samples(st.steady_window_s, sample_every, dt_s)
        check = max(1, int(round(1000 / sample_every))) * sample_every
        steady = dict(m=m, tol=st.steady_tol, u_flow=st.u_flow / sim.units.velocity,
                      t_min=max(2 * st.steady_window_s, st.preflow_min_s) / tu * (1 - 1e-9), check=check)
        lines += _stage("preflow", math.radians(theta_top), 0.0, n_pre, steady=steady, **kw)
        total += n_pre
    lines += ["write_restart steady.restart"]
    desc = _describe(sim, Protocol.constant(theta_top), total * dt_s, preflow_s=0.0, window_s=st.window_s,
                     sample_every=sample_every, pair=pair, steps_run=total, kind="preflow")
    _write_run_dir(directory, sim, lines, desc, data=top_restart is None)
    run(directory, np_, progress=progress)
    restart = os.path.join(directory, "steady.restart")
    if not n_pre:
        name = "top" if top_restart is None else None
        u = np.nan
        if name:
            ts = series_si(desc, read_series(os.path.join(directory, SERIES.format(stage=name))))
            u = float(np.mean(ts["u_top_m_s"][len(ts["u_top_m_s"]) // 2:]))
        return dict(restart=restart, u=u, flowed_s=0.0, drift=np.nan, drift_prev=np.nan)
    ts = series_si(desc, read_series(os.path.join(directory, SERIES.format(stage="preflow"))))
    res = trailing_steady_series(ts["t_s"], ts["u_top_m_s"], st.steady_window_s, st.steady_tol, st.u_flow)
    halted = ts["t_s"][-1] < st.preflow_s * (1 - 1e-9) - sample_every * dt_s
    if not (halted or res["all_steady"]):
        raise NotSteadyError(
            f"the LAMMPS pre-flow in {directory} at {theta_top:g} deg was not steady within its limit of "
            f"{st.preflow_s:g} s: the drift of u_top between the halves of the last {st.steady_window_s:g} s is "
            f"{float(res['drift']):+.3g} (tolerance {st.steady_tol:g}), u_top {float(res['u_top_m_s']):.3g} m/s "
            f"(flowing above {st.u_flow:g}); raise the limit (--preflow) or check that the layer flows at this angle")
    return dict(restart=restart, u=float(res["u_top_m_s"]), flowed_s=float(ts["t_s"][-1]), drift=float(res["drift"]),
                drift_prev=float(res["drift_prev"]))


def ramp_from_restart(sim, directory: str, restart: str, protocol: Protocol, duration_s: float, *,
                      window_s: float = DETECT_WINDOW_S, sample_every: int = 100, pair: str = "hooke",
                      np_: int = 1, progress: bool = False) -> dict:
    """A ramp (``protocol``) from a LAMMPS restart file (state and springs), in ``directory``
    (an export directory: ``import_run`` reads it); returns import_run's result."""
    sample_every = max(1, int(sample_every))
    dt = float(np.asarray(sim.law.dt))
    dt_s = dt * sim.units.time
    p = {k: float(np.asarray(getattr(protocol, k)).reshape(-1)[0]) for k in ("theta0", "theta_dot", "u_threshold",
                                                                         "is_stop")}
    n = _steps(sim, duration_s)
    lines = [f"# granular_jax -> LAMMPS: {protocol.columns()['protocol']} ramp from {os.path.basename(restart)}",
             *_header(sim, pair, read=os.path.relpath(restart, directory)),
             *_stage("run", p["theta0"], p["theta_dot"] * sim.units.time, n, dt=dt, sample_every=sample_every,
                     m_window=_window_samples(window_s, sample_every, dt_s),
                     detect=(p["u_threshold"] / sim.units.velocity, p["is_stop"] > 0.5))]
    desc = _describe(sim, protocol, duration_s, preflow_s=0.0, window_s=window_s, sample_every=sample_every,
                     pair=pair, steps_run=n, restart=os.path.abspath(restart))
    _write_run_dir(directory, sim, lines, desc, data=False)
    run(directory, np_, progress=progress)
    return import_run(directory, os.path.join(directory, "run"))


def start_stop_angles(kept: dict, rates, st=None, *, start_theta0=None, u_start=None, u_stop=None,
                      max_duration_s=None, out=None, work: str | None = None, np_: int = 1, progress: bool = True,
                      sample_every: int = 100, pair: str = "hooke"):
    """:func:`granular_jax.dem.flowcurve.start_stop_angles` on LAMMPS: the same packings,
    rates, thresholds, windows, durations and rows (plus ``engine``, ``lammps_dir``), written
    as angles.csv / angles_all.csv to ``out``. ``kept``: from :func:`flow_curve` (``keep``)
    or :func:`packings_for_angles`. Start ramps: ``export`` runs of the settled packings at
    rest at start_theta0; stop ramps: :func:`steady_top` then one :func:`ramp_from_restart`
    per rate from the same steady state."""


    st = (st or Settings()).validate()
    rates = [float(r) for r in rates]
    check_positive("rate", rates, "deg/s")
    u_start = START_U_T if u_start is None else float(u_start)
    u_stop = STOP_U_DEM if u_stop is None else float(u_stop)
    start_theta0 = st.start_theta0_deg if start_theta0 is None else float(start_theta0)
    executable("lmp", "lammps")
    work = work or (os.path.join(out, "lammps") if out else tempfile.mkdtemp(prefix="gj_lammps_"))
    kw = dict(window_s=st.window_s, sample_every=sample_every, pair=pair, np_=np_, progress=progress)
    rows = []
    for h, (settled, tops, theta_top) in kept.items():
        d_m = settled[0].units.length
        for prot in ("start", "stop"):
            span = 90.0 - start_theta0 if prot == "start" else theta_top
            dur = max_duration_s or min(60.0, span / min(rates))
            pre = {}
            if prot == "stop":
                for i, sim in enumerate(settled):
                    pre[i] = steady_top(sim, os.path.join(work, f"h{h:g}_p{i}", "preflow"), theta_top, st,
                                        top_restart=tops[i], sample_every=sample_every, pair=pair, np_=np_,
                                        progress=progress)
            for r in rates:
                for i, sim in enumerate(settled):
                    d = os.path.join(work, f"h{h:g}_p{i}", f"{prot}_r{r:g}")
                    if prot == "start":
                        protocol = Protocol.start(r, u_start, start_theta0)
                        export(sim, d, protocol, dur, profile_snapshots=0, window_s=st.window_s,
                               sample_every=sample_every, pair=pair)
                        run(d, np_, progress=progress)
                        res = import_run(d, os.path.join(d, "run"))
                    else:
                        res = ramp_from_restart(sim, d, pre[i]["restart"], Protocol.stop(r, u_stop, theta_top), dur,
                                                **kw)
                    th = res.get(f"theta_{prot}_deg")
                    rows.append(dict(protocol=prot, h_over_d=float(h), d_m=d_m, rate_deg_s=r,
                                     u_t_m_s=u_start if prot == "start" else u_stop,
                                     theta_deg=float("nan") if th is None else float(th),
                                     detected=bool(res["detected"]), packing=i,
                                     theta0_deg=start_theta0 if prot == "start" else float(theta_top),
                                     ramp_start_u_top_m_s=pre[i]["u"] if prot == "stop" else float("nan"),
                                     preflow_s_used=pre[i]["flowed_s"] if prot == "stop" else float("nan"),
                                     engine="lammps", lammps_dir=d))
            if out is not None:
                write_angles(out, rows)
    return rows
