"""The importer: a LAMMPS run's output as the files ``dem run`` writes.

:func:`read_series` / :func:`lammps_series_si` (the per-sample series file of a stage, in SI),
:func:`read_dump` and :func:`frames_to_state` / :func:`sim_from_frame` (dump frames as our
state or a :class:`~granular_jax.dem.sim.Sim`), :func:`snapshot_profiles` (profiles from
snapshot dumps), :func:`import_run` (``timeseries.csv``, ``result.json``, ``profiles.csv``),
:func:`trailing_steady_series` (the steadiness test of ``dem run`` on a recorded series),
:func:`check_masses`.
"""

from __future__ import annotations

import math
import os
import subprocess

import jax
import jax.numpy as jnp
import numpy as np

from ...protocol import (
    THETA_LIMIT_DEG,
    Protocol,
    first_detection,
)
from ...tables import read_json, write_result, write_timeseries
from ..files import write_profiles
from ..measure import (
    STEADY_TOL,
    U_FLOW,
    add_sums,
    profile_sums_jit,
    profiles,
    steady_stats,
)
from ..neighbors import History, capacities
from ..sim import new_sim
from ..system import Chute, Law, Units
from .export import (
    DATA,
    EXPORT,
    SERIES,
    SERIES_COLUMNS,
)
from .runner import LammpsError, executable


def read_series(path: str) -> dict:
    """A ``series_<stage>.txt`` (fix ave/time file) as columns :data:`SERIES_COLUMNS`
    (internal units, theta in rad)."""
    rows = []
    try:
        with open(path, "rb") as f:
            data = f.read()
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a LAMMPS series (byte {e.start} is not UTF-8)") from None
    for line_no, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        cells = line.split()
        if len(cells) != len(SERIES_COLUMNS):
            raise ValueError(f"{path}: line {line_no} has {len(cells)} columns, a series {len(SERIES_COLUMNS)} "
                             f"({', '.join(SERIES_COLUMNS)}): cut off?")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(k for k, c in zip(SERIES_COLUMNS, cells) if not _is_number(c))
            raise ValueError(f"{path}: line {line_no}, column {bad}: not a number") from None
    a = np.asarray(rows, float).reshape(-1, len(SERIES_COLUMNS))
    return {k: a[:, i] for i, k in enumerate(SERIES_COLUMNS)}


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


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


def lammps_series_si(desc: dict, s: dict) -> dict:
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


def snapshot_profiles(directory: str, desc: dict, theta: float, atoms_file: str = "snap.dump",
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
    ts = lammps_series_si(desc, s)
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
        pre = lammps_series_si(desc, read_series(os.path.join(directory, SERIES.format(stage="preflow"))))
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
            profiles = snapshot_profiles(directory, desc, float(pl["theta0"]))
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
