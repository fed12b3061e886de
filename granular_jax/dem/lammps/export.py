"""Export: a packing or Sim as a LAMMPS data file and an input script running a protocol.

:func:`export` writes ``data.lmp`` (:func:`write_data`: grains as ``atom_style sphere``,
density 1, the base type 2), ``in.lmp`` (:func:`input_script`: the contact law, gravity
from theta(t), the u_top computes, one block of lines per stage, detection by ``fix halt``)
and ``export.json`` (what the importer needs: units, law, protocol, stages). The mapping of
our model onto LAMMPS is in :mod:`granular_jax.dem.lammps`.
"""

from __future__ import annotations

import math
import os

import jax.numpy as jnp
import numpy as np

from ..._checks import check_choice, check_nonnegative, check_positive
from ...io import atomic_write, write_json
from ...protocol import (
    DETECT_WINDOW_S,
    THETA_LIMIT_DEG,
    Protocol,
)
from ..files import load_sim
from ..measure import (
    SURFACE_BIN,
    SURFACE_DEPTH,
)
from ..neighbors import History, capacities
from ..sim import new_sim

PAIR_STYLES = ("granular", "hooke")
DATA = "data.lmp"
INPUT = "in.lmp"
EXPORT = "export.json"
SERIES = "series_{stage}.txt"
SERIES_COLUMNS = ("step", "t", "theta", "u_top", "u_window", "ke", "erot", "z_max", "n_contacts")


def single(sim):
    if sim.batched:
        raise ValueError("lammps export takes a single system (one packing), not a batch")
    return sim


def fresh_springs(sim):
    """The single Sim ``sim`` with every tangential spring zeroed (grain-grain ``shear`` and
    base ``bshear``; positions, velocities, spins, tables and step unchanged) and its t = 0
    forces re-evaluated with them: the state an export starts LAMMPS from (a data file
    carries no contact history), for running our engine beside it (benchmarks/bench_lammps.py
    ``--case fresh`` measures what the lost springs cost)."""
    single(sim)
    st, c = sim.state, sim.state.contacts
    hist = History(c.nbrs.idx, jnp.zeros_like(c.shear), c.bi, c.bk, jnp.zeros_like(c.bshear))
    out = new_sim(st.pos, st.vel, st.omega, sim.chute, sim.law, sim.protocol, sim.units, skin=sim.skin,
                  block_steps=sim.block_steps, blocks_per_chunk=sim.blocks_per_chunk, schedule=sim.schedule,
                  history=hist, step=int(np.asarray(st.step)), max_block_steps=sim.max_block_steps,
                  min_capacity=capacities(c), exact_capacity=True)
    out = out.replace(open_end=sim.open_end)
    return out


def write_data(path: str, sim) -> None:
    """LAMMPS data file (``atom_style sphere``, internal units) of a single-system Sim:
    ids 1..N in our order (the base first, type 2; mobile grains type 1), diameter, density 1,
    x, y = our z; velocities (vx, vy = our vz) and angular velocity (0, 0, -omega)."""
    single(sim)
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


def header(sim, pair: str = "hooke", skin: float | None = None, read: str | None = None) -> list[str]:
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


def stage_lines(name: str, theta0: float, theta_dot: float, steps: int, *, dt: float, sample_every: int, m_window: int,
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


def window_samples(window_s: float, sample_every: int, dt_s: float) -> int:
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
    single(sim)
    check_choice("pair", pair, PAIR_STYLES)
    law, units = sim.law, sim.units
    p = {k: float(np.asarray(getattr(protocol, k)).reshape(-1)[0]) for k in ("theta0", "theta_dot", "u_threshold",
                                                                         "is_stop")}
    dt = float(np.asarray(law.dt))
    kind = protocol.columns()["protocol"]
    n_run = int(math.ceil(float(duration_s) / (dt * units.time) - 1e-9))
    n_pre = int(math.ceil(float(preflow_s) / (dt * units.time) - 1e-9)) if kind == "stop" else 0
    sample_every = max(1, int(sample_every))
    m_window = window_samples(window_s, sample_every, dt * units.time)
    tu = units.time
    L = [f"# granular_jax -> LAMMPS: {kind} run, theta0 = {math.degrees(p['theta0']):.6g} deg, "
         f"rate = {math.degrees(abs(p['theta_dot'])):.6g} deg/s, {n_pre} pre-flow + at most {n_run} steps",
         *header(sim, pair, skin)]
    kw = dict(dt=dt, sample_every=sample_every, m_window=m_window, restart_every=restart_every)
    if n_pre > 0:
        L += stage_lines("preflow", p["theta0"], 0.0, n_pre, **kw)
    snap = None
    if snapshot_every > 0:
        first = int(math.ceil(float(snapshot_from_s) / (dt * tu) / snapshot_every)) * snapshot_every
        snap = (snapshot_every, first, "snap", "snapc")
    detect = (p["u_threshold"] / units.velocity, p["is_stop"] > 0.5) if kind != "steady" else None
    L += stage_lines("run", p["theta0"], p["theta_dot"] * tu, n_run, detect=detect, trace_every=trace_every,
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
    if int(restart_every) < 0:
        raise ValueError(f"restart-every must be >= 0 steps (0: none), got {restart_every}")
    if int(profile_snapshots) < 0:
        raise ValueError(f"snapshots must be >= 0, got {profile_snapshots}")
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
        sim = single(sim_or_path)
    if sim.open_end is not None:
        raise ValueError(f"lammps export: {meta.get('packing', 'the system')!r} is an open chute (dem prepare --open): "
                         "only periodic chutes are exported (its walls and gate would be written as mobile grains)")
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
    desc = describe(sim, protocol, duration_s, preflow_s=preflow_s if kind == "stop" else 0.0, window_s=window_s,
                     sample_every=sample_every, pair=pair, steps_run=n_run, trace_every=trace_every,
                     snapshot_every=snap_every, meta=meta)
    write_json(os.path.join(out, EXPORT), desc)
    return desc


def describe(sim, protocol: Protocol, duration_s: float, *, preflow_s: float, window_s: float, sample_every: int,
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


def steps_in(sim, seconds: float) -> int:
    return int(math.ceil(float(seconds) / (float(np.asarray(sim.law.dt)) * sim.units.time) - 1e-9))


def write_run_dir(directory: str, sim, lines: list[str], desc: dict, data: bool = True) -> None:

    os.makedirs(directory, exist_ok=True)
    if data:
        write_data(os.path.join(directory, DATA), sim)

    def w(tmp):
        with open(tmp, "w") as f:
            f.write("\n".join(lines + ['print "granular_jax: done at step $(step)"']) + "\n")
    atomic_write(os.path.join(directory, INPUT), w)
    write_json(os.path.join(directory, EXPORT), desc)
