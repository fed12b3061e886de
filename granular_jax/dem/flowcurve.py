"""DEM flow curves (steady runs over angles x thicknesses) and start/stop angle ensembles.

Flow curves (the input of :mod:`granular_jax.calibrate`):

- per thickness h, ``packings`` packings are prepared
  (:func:`granular_jax.dem.prepare.prepare_packings`: pour, flow at 24 deg, settle at 8 deg);
  they share the grain count (it is fixed by h), so they run as one vmapped batch
  (:func:`granular_jax.dem.batch.batch_sims`, spread over the devices by member when there
  are several: :func:`granular_jax.dem.sim.new_sim`);
- the batch descends an angle ladder: the highest angle first (from rest, for
  ``first_factor`` x ``duration_s``), then every lower angle from the state of the one above
  (``duration_s`` each). A descending ladder starts every run from a flow close to its own
  steady state, so the transients are short; a run that stops stays in the table, flagged;
- per run, the last ``1 - transient_fraction`` of its time is the measurement window
  (:func:`granular_jax.dem.steady.steady_measure`, by simulated time): u_top mean and spread
  (standard deviation of the per-block u_top), and the coarse-grained profiles of every
  member (one snapshot per chunk).

Definitions (also in the tables; they live in :mod:`granular_jax.dem.measure`):

- ``flowing``, ``steady``, ``drift``, ``u_late_m_s``: :func:`~granular_jax.dem.measure.steady_stats`
  (flowing: the mean u_top over the last quarter of the window exceeds ``u_flow``, 5e-3 m/s;
  steady: flowing and a half-window drift below ``steady_tol``, 5 %). A run that is still
  accelerating or decelerating is kept and flagged, never dropped;
- ``mu_minus_tan``: the bulk mean mu minus tan(theta) (the momentum balance of a uniform
  layer says 0 when steady: an accelerating layer has mu < tan theta); ``steady_momentum``:
  steady and |mu_minus_tan| < ``momentum_tol`` (0.005), the momentum-balance test. It is a
  separate flag: ``steady`` (which the calibration reads) stays the drift test, so tables
  and tests made with the drift test keep their meaning;
- bulk bins: :func:`~granular_jax.dem.measure.bulk` (above the base surface z = 1.5 d and
  below the free surface by at least ``margin``, 2 d, phi >= ``phi_min``, 0.3; the free
  surface is :func:`~granular_jax.dem.measure.surface_height`);
- phi is the 3D-equivalent volume fraction (mass per x-z area / (rho d), SPEC section 3);
  runs.csv's ``phi`` is its mean over the bulk bins, ``I_mean``/``mu_mean`` the bulk means
  of the local values; ``h_over_d`` is the nominal thickness of :func:`prepare` (mass / (rho
  phi_ref d L_x), phi_ref = 0.52), ``h_surface_over_d`` the measured surface above the base.

Tables written by :func:`flow_curve` (see :mod:`granular_jax.tables`): ``runs.csv`` (all runs),
``local.csv`` (bulk bins of the flowing runs; ``steady`` says whether their run was steady) and
``flowcurve.nc`` (both, as netCDF: dims ``run`` and ``bin``).

Start/stop angles (:func:`start_stop_angles`): start ramps from the settled packings (whose
flow stage ran until steady) and stop ramps from a *measured* steady flow at the ladder's top
angle (flowed on until the steadiness test passes, ``Settings.steady_window_s``; at most
``Settings.preflow_s``, else NotSteadyError; angles.csv records ``ramp_start_u_top_m_s``
and ``preflow_s_used``), vmapped over packings x rates, written as
``angles.csv`` (:data:`granular_jax.tables.ANGLES`, checked: one row per packing and detected
ramp; undetected ramps go to ``angles_all.csv`` only).

The command line (``granular-jax dem flow-curve``, ``dem angles``) is
:mod:`granular_jax.cli.dem`; every default is in :class:`granular_jax.dem.settings.Settings`.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from .._checks import check_positive, check_range
from ..io import atomic_write, write_csv, write_json, write_netcdf
from ..params import Material
from ..protocol import STOP_U_DEM, START_U_T, Protocol
from ..tables import write_angles as write_angles_table
from ..tables import LOCAL_COLUMNS, write_local, write_runs
from .measure import Z_BASE, bulk
from .prepare import check_geometry, prepare_packings
from .batch import batch_sims, member, stack_members
from .driver import advance, restart
from .progress import Progress
from .ramps import ramp
from .series import series_si
from .sim import Sim
from .steady import flow_until_balanced, flow_until_steady, steady_measure
from .settings import Settings


def steady_at(batched: Sim, angle_deg: float, duration_s: float, st: Settings, on_chunk=None,
              carry: dict | None = None) -> dict:
    """One steady run of a batch at a fixed angle from t = 0: :func:`steady_measure` over
    ``duration_s``, or with ``st.until_steady_s`` > 0 :func:`flow_until_balanced` (until steady
    by the drift test and the momentum balance over the trailing ``st.steady_window_s``, at
    most until_steady_s; then measured over ``duration_s``; ``carry`` as there: a non-empty
    one resumes a checkpointed ``batched`` where it stood)."""
    b = int(np.asarray(batched.state.step).shape[0])
    if st.until_steady_s > 0:
        if not carry:
            restart(batched, stack_members([Protocol.constant(angle_deg)] * b))
        return flow_until_balanced(batched, st.until_steady_s, window_s=st.steady_window_s, measure_s=duration_s,
                                   momentum_tol=st.momentum_tol, steady_tol=st.steady_tol, u_flow=st.u_flow,
                                   dz=st.dz, margin=st.margin, phi_min=st.phi_min, on_chunk=on_chunk, carry=carry)
    if carry:
        raise ValueError("carry: only a run until steady (until_steady_s > 0) resumes mid-way")
    restart(batched, stack_members([Protocol.constant(angle_deg)] * b))
    return steady_measure(batched, duration_s, transient_fraction=st.transient_fraction, steady_tol=st.steady_tol,
                          u_flow=st.u_flow, dz=st.dz, on_chunk=on_chunk)


def ladder(batched: Sim, h_over_d: float, angles_deg, st: Settings, *, first_run: int = 0, pbar=None,
           keep_top=False):
    """Descend the angle ladder with a batched sim. Returns (runs rows, local rows, top_state):
    ``top_state`` is a copy of the batch's state after the top angle (for stop ramps)."""
    units = batched.units
    runs, local = [], []
    top = None
    for j, a in enumerate(sorted(angles_deg, reverse=True)):
        dur = st.duration_s * (st.first_factor if j == 0 else 1.0)
        cb = pbar
        t0 = time.perf_counter()
        res = steady_at(batched, a, dur, st, on_chunk=cb)
        wall = time.perf_counter() - t0
        if j == 0 and keep_top:
            top = dataclasses.replace(batched, series={})
        r, lo = run_rows(res, a, h_over_d, dur, wall, st, units, first_run=first_run + len(runs))
        runs += r
        local += lo
    return runs, local, top


def run_rows(res: dict, angle_deg: float, h_over_d: float, duration_s: float, wall_s: float, st: Settings, units,
             first_run: int = 0):
    """The runs.csv and local.csv rows of one steady measurement of a batch (``res`` of
    :func:`steady_measure` or :func:`flow_until_balanced`, with member_profiles) at
    ``angle_deg``: one run per member, numbered from ``first_run``; bulk bins of the flowing
    members (:func:`granular_jax.dem.measure.bulk`). wall_s: the batch's wall time."""
    a = float(angle_deg)
    b = len(res["member_profiles"])
    window = np.broadcast_to(np.asarray(res["window_s"][1], float) - np.asarray(res["window_s"][0], float), (b,))
    runs, local = [], []
    for i in range(b):
        run = first_run + i
        pr = res["member_profiles"][i]
        bk = bulk(pr, st.margin, st.phi_min)
        steady, flowing = bool(np.atleast_1d(res["steady"])[i]), bool(np.atleast_1d(res["flowing"])[i])
        mu_minus_tan = float(bk["mu"] - np.tan(np.deg2rad(a)))  # NaN without bulk bins
        pick = lambda k, i=i: float(np.atleast_1d(res[k])[i])  # noqa: E731
        runs.append(dict(run=run, angle_deg=a, h_over_d=float(h_over_d), d_m=units.length,
                         u_top_m_s=pick("u_top_m_s"), u_top_std_m_s=pick("u_top_std_m_s"),
                         phi=bk["phi"], steady=steady, flowing=flowing, drift=pick("drift"),
                         u_late_m_s=pick("u_late_m_s"), I_mean=bk["I"], mu_mean=bk["mu"],
                         mu_minus_tan=mu_minus_tan,
                         steady_momentum=bool(steady and abs(mu_minus_tan) < st.momentum_tol),
                         n_bulk_bins=bk["n_bins"], h_surface_over_d=bk["z_surface"] - Z_BASE,
                         packing=i, duration_s=float(res.get("flowed_s", duration_s)),
                         window_s=float(window[i]), lx_over_d=st.lx,
                         stiffness_scale=st.stiffness_scale, wall_s=wall_s / b))
        if "steady_balance" in res:  # flow_until_balanced: the momentum balance of the layer
            runs[-1].update(mu_minus_tan_se=pick("mu_minus_tan_se"), accel_over_g_cos=pick("accel_over_g_cos"),
                            steady_balance=bool(np.atleast_1d(res["steady_balance"])[i]),
                            passed_s=float(res["passed_s"]), steady_window_s=float(st.steady_window_s))
        if flowing:
            for k in np.flatnonzero(bk["mask"]):
                local.append(dict(run=run, z_over_d=float(pr["z"][k] - Z_BASE), I=float(pr["I"][k]),
                                  mu=float(pr["mu"][k]), phi=float(pr["phi"][k]),
                                  shear_rate_1_s=float(pr["shear_rate"][k] / units.time),
                                  sigma_zz_pa=float(pr["sigma_zz"][k] * units.stress),
                                  u_m_s=float(pr["u"][k] * units.velocity), steady=steady))
    return runs, local


def check_grid(h_list, angles):
    """The campaign's thicknesses [d] and angles [deg] as lists (ValueError if empty or out
    of range)."""
    h_list, angles = list(h_list), list(angles)
    if not h_list:
        raise ValueError("h: no thicknesses given")
    if not angles:
        raise ValueError("angle: no angles given")
    for h in h_list:
        check_positive("h", h, "d")
    check_range("angle", angles, 0.0, 90.0, "deg")
    return h_list, angles


def flow_curve(h_list, angles, st: Settings = Settings(), out: str | None = None, progress=True, log=None,
               keep=False):
    """Steady runs over angles x thicknesses (see the module docstring).

    h_list: thicknesses [d]; angles: [deg]. Writes runs.csv, local.csv, flowcurve.nc to
    ``out`` when given. Returns (runs rows, local rows[, {h: (settled sims, top batched sim,
    top angle)} with ``keep``]).
    """
    h_list, angles = check_grid(h_list, angles)
    st.validate()
    for h in h_list:
        check_geometry(h, st.lx)
    runs, local, kept = [], [], {}
    for h in h_list:
        sims = prepare_packings(h, st, Material(), log=log)
        settled = [dataclasses.replace(s, series={}) for s in sims] if keep else None
        bsim = batch_sims(sims)
        total_s = sum(st.duration_s * (st.first_factor if j == 0 else 1.0) for j in range(len(angles)))
        pbar = Progress(f"flow curve h = {h:g} d", total_s, disable=not progress)
        r, lo, top = ladder(bsim, h, angles, st, first_run=len(runs), pbar=pbar, keep_top=keep)
        pbar.close()
        runs += r
        local += lo
        if keep:
            kept[h] = (settled, top, max(angles))
        if out is not None:  # after every thickness: a partial table survives an interruption
            write_tables(out, runs, local, st)
    return (runs, local, kept) if keep else (runs, local)


def write_tables(out: str, runs: list[dict], local: list[dict], st: Settings | None = None) -> dict:
    """runs.csv, local.csv (:mod:`granular_jax.tables`), flowcurve.nc and settings.json in
    ``out``; returns their paths."""
    import xarray as xr  # imported on use: heavy (pandas), only the netCDF table needs it

    os.makedirs(out, exist_ok=True)
    paths = dict(runs=os.path.join(out, "runs.csv"), local=os.path.join(out, "local.csv"),
                 netcdf=os.path.join(out, "flowcurve.nc"), settings=os.path.join(out, "settings.json"))
    write_runs(paths["runs"], runs)
    if local:
        write_local(paths["local"], local)
    else:  # no run flowed: the header only (io.write_csv drops the keys of empty columns)
        def header(tmp):
            with open(tmp, "w") as f:
                f.write(",".join(LOCAL_COLUMNS) + "\n")
        atomic_write(paths["local"], header)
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


def start_stop_angles(kept: dict, rates, st: Settings = Settings(), *, start_theta0=None, u_start=START_U_T,
                      u_stop=STOP_U_DEM, max_duration_s=None, out=None, progress=True):
    """DEM start and stop ramps for several packings and rates; rows in the angles.csv format.

    kept: {h: (settled single sims, batched sim flowing at theta_top, theta_top)} as
    :func:`flow_curve` returns with ``keep=True`` (or :func:`packings_for_angles`). Start ramps
    begin at rest at ``start_theta0`` (default ``st.start_theta0_deg``; the settled packing,
    tilted at once), stop ramps from the steady flow at theta_top; each (protocol, h) is one
    batch of packings x rates, detected over ``st.window_s``. Writes angles.csv (detected
    ramps) and angles_all.csv (all) to ``out``.
    """
    rates = [float(r) for r in rates]
    check_positive("rate", rates, "deg/s")
    start_theta0 = st.start_theta0_deg if start_theta0 is None else float(start_theta0)
    rows = []
    for h, (settled, top, theta_top) in kept.items():
        d_m = settled[0].units.length
        for prot in ("start", "stop"):
            if prot == "start":
                members = [s for _ in rates for s in settled]
                protos = [Protocol.start(r, u_start, start_theta0) for r in rates for _ in settled]
                span = 90.0 - start_theta0
            else:
                singles, pre = _steady_top(top, theta_top, st, progress, f"pre-flow of the stop ramps, h = {h:g} d")
                members = [s for _ in rates for s in singles]
                protos = [Protocol.stop(r, u_stop, theta_top) for r in rates for _ in singles]
                span = theta_top
            bsim = batch_sims(members, protos)
            dur = max_duration_s or min(60.0, span / min(rates))
            pbar = Progress(f"{prot} ramps h = {h:g} d", dur, disable=not progress)
            res = ramp(bsim, window_s=st.window_s, max_duration_s=dur, on_chunk=pbar)
            pbar.close()
            for k, (r, th, ok) in enumerate(zip([r for r in rates for _ in settled], res["theta_detect_deg"],
                                               res["detected"])):
                p_k = k % len(settled)
                rows.append(dict(protocol=prot, h_over_d=float(h), d_m=d_m, rate_deg_s=r,
                                 u_t_m_s=u_start if prot == "start" else u_stop, theta_deg=float(th),
                                 detected=bool(ok), packing=p_k,
                                 theta0_deg=start_theta0 if prot == "start" else float(theta_top),
                                 ramp_start_u_top_m_s=float(pre["u"][p_k]) if prot == "stop" else float("nan"),
                                 preflow_s_used=float(pre["flowed_s"]) if prot == "stop" else float("nan")))
            if out is not None:
                write_angles(out, rows)
    return rows


def _steady_top(top: Sim, theta_top: float, st: Settings, progress=True, desc="pre-flow"):
    """The members of ``top`` (a batch flowing at theta_top) flowed on at theta_top until
    steady (:func:`granular_jax.dem.steady.flow_until_steady` over ``st.steady_window_s``, at
    least ``st.preflow_min_s``, at most ``st.preflow_s``; NotSteadyError past it), as single
    sims, and dict(u = per-member mean u_top of the trailing window [m/s], flowed_s).
    ``st.steady_window_s = 0``: the members as they are (u over top's recorded series)."""
    b = int(np.asarray(top.state.step).shape[0])
    if not st.steady_window_s:
        u = series_si(top)["u_top_m_s"] if top.series else np.full((1, b), np.nan)
        return [member(top, i) for i in range(b)], dict(u=np.mean(u[len(u) // 2:], axis=0), flowed_s=0.0)
    pre = dataclasses.replace(top, series={})
    restart(pre, stack_members([Protocol.constant(theta_top)] * b))
    pbar = Progress(desc, st.preflow_s, disable=not progress)
    res = flow_until_steady(pre, st.preflow_s, window_s=st.steady_window_s, steady_tol=st.steady_tol,
                            u_flow=st.u_flow, min_s=st.preflow_min_s, on_chunk=pbar,
                            what=f"the {desc} (all members)")
    pbar.close()
    return [member(pre, i) for i in range(b)], dict(u=np.atleast_1d(res["u_top_m_s"]), flowed_s=res["flowed_s"])


def write_angles(out: str, rows: list[dict]) -> dict:
    """angles_all.csv (every ramp) and angles.csv (the detected ones, checked by
    :func:`granular_jax.tables.write_angles`; not written if none) in ``out``."""
    os.makedirs(out, exist_ok=True)
    paths = dict(angles=os.path.join(out, "angles.csv"), all=os.path.join(out, "angles_all.csv"))
    write_csv(paths["all"], rows)
    det = [r for r in rows if r["detected"]]
    if det:
        write_angles_table(paths["angles"], det)
    return paths


def packings_for_angles(h_list, st: Settings = Settings(), theta_top: float | None = None, log=None) -> dict:
    """Settled packings and a batch flowing at theta_top (default ``st.theta_top_deg``) for
    ``st.duration_s`` per h, for :func:`start_stop_angles` when no flow curve was run."""
    theta_top = st.theta_top_deg if theta_top is None else float(theta_top)
    kept = {}
    for h in h_list:
        check_geometry(h, st.lx)
        sims = prepare_packings(h, st, Material(), log=log)
        settled = [dataclasses.replace(s, series={}) for s in sims]
        b = batch_sims(sims)
        restart(b, stack_members([Protocol.constant(theta_top)] * len(sims)))
        advance(b, duration_s=st.duration_s)
        kept[h] = (settled, b, theta_top)
    return kept
