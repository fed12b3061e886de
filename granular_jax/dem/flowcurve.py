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
and ``preflow_s_used``), over packings x rates, written as
``angles.csv`` (:data:`granular_jax.tables.ANGLES`, checked: one row per packing and detected
ramp; undetected ramps go to ``angles_all.csv`` only).

One campaign, two engines: :func:`flow_curve`, :func:`packings_for_angles` and
:func:`start_stop_angles` take the engine that runs the flows as ``engine``: :class:`OurEngine`
(the default: the packings of one thickness as one vmapped batch) or
:class:`granular_jax.dem.lammps.LammpsEngine` (the same packings, angles, durations, windows,
steadiness test and rows, the flows on LAMMPS; its rows add ``engine`` and ``lammps_dir``). An
engine has ``started(out)`` (the engine ready to write under ``out``), ``ladder(settled, h,
angles, st, keep=, progress=)`` (per angle, descending: (angle, one record per packing), and
the state after the top angle when ``keep``), ``top_flow(settled, theta_top, st)`` (that state
without a ladder), ``preflow(h, settled, top, theta_top, st, progress)`` (per packing: where
its stop ramps start and dict(u, flowed_s) of the steady pre-flow) and ``ramps(h, kind,
settled, starts, protocols, duration_s, st, progress)`` (per (rate, packing, protocol):
(theta [deg], detected, extra row fields)).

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
              carry: dict | None = None) -> tuple[Sim, dict]:
    """One steady run of a batch at a fixed angle from t = 0, as (sim, statistics): :func:`steady_measure` over
    ``duration_s``, or with ``st.until_steady_s`` > 0 :func:`flow_until_balanced` (until steady
    by the drift test and the momentum balance over the trailing ``st.steady_window_s``, at
    most until_steady_s; then measured over ``duration_s``; ``carry`` as there: a non-empty
    one resumes a checkpointed ``batched`` where it stood)."""
    b = int(np.asarray(batched.state.step).shape[0])
    if st.until_steady_s > 0:
        if not carry:
            batched = restart(batched, stack_members([Protocol.constant(angle_deg)] * b))
        return flow_until_balanced(batched, st.until_steady_s, window_s=st.steady_window_s, measure_s=duration_s,
                                   momentum_tol=st.momentum_tol, steady_tol=st.steady_tol, u_flow=st.u_flow,
                                   dz=st.dz, margin=st.margin, phi_min=st.phi_min, on_chunk=on_chunk, carry=carry)
    if carry:
        raise ValueError("carry: only a run until steady (until_steady_s > 0) resumes mid-way")
    batched = restart(batched, stack_members([Protocol.constant(angle_deg)] * b))
    return steady_measure(batched, duration_s, transient_fraction=st.transient_fraction, steady_tol=st.steady_tol,
                          u_flow=st.u_flow, dz=st.dz, on_chunk=on_chunk)


class OurEngine:
    """This package's DEM as the engine of the campaigns (see the module docstring): the packings
    of one thickness run as one vmapped batch (:func:`granular_jax.dem.batch.batch_sims`)."""

    name = "ours"

    def started(self, out: str | None) -> OurEngine:
        return self

    def ladder(self, settled, h, angles, st: Settings, *, keep: bool = False, progress: bool = True):
        """The batch of ``settled`` down the angle ladder (:func:`steady_at` per angle)."""
        batched = batch_sims(settled)
        total_s = sum(st.duration_s * (st.first_factor if j == 0 else 1.0) for j in range(len(angles)))
        pbar = Progress(f"flow curve h = {h:g} d", total_s, disable=not progress)
        out, top = [], None
        for j, a in enumerate(sorted(angles, reverse=True)):
            dur = st.duration_s * (st.first_factor if j == 0 else 1.0)
            t0 = time.perf_counter()
            batched, res = steady_at(batched, a, dur, st, on_chunk=pbar)
            wall = time.perf_counter() - t0
            if j == 0 and keep:
                top = batched.replace(series={})
            out.append((a, member_records(res, dur, wall)))
        pbar.close()
        return out, top

    def top_flow(self, settled, theta_top: float, st: Settings):
        """The batch of ``settled`` flowing at theta_top for ``st.duration_s``."""
        b = restart(batch_sims(settled), stack_members([Protocol.constant(theta_top)] * len(settled)))
        return advance(b, duration_s=st.duration_s)

    def preflow(self, h, settled, top, theta_top: float, st: Settings, progress: bool = True):
        """The members of ``top`` flowed on until steady (:func:`_steady_top`)."""
        singles, pre = _steady_top(top, theta_top, st, progress, f"pre-flow of the stop ramps, h = {h:g} d")
        return singles, [dict(u=float(pre["u"][i]), flowed_s=float(pre["flowed_s"])) for i in range(len(singles))]

    def ramps(self, h, kind: str, settled, starts, protocols, duration_s: float, st: Settings, progress: bool = True):
        """Every (rate, packing) ramp as one vmapped batch (:func:`granular_jax.dem.ramps.ramp`)."""
        bsim = batch_sims([starts[i] for _, i, _ in protocols], [p for _, _, p in protocols])
        pbar = Progress(f"{kind} ramps h = {h:g} d", duration_s, disable=not progress)
        _, res = ramp(bsim, window_s=st.window_s, max_duration_s=duration_s, on_chunk=pbar)
        pbar.close()
        return [(float(th), bool(ok), {}) for th, ok in zip(res["theta_detect_deg"], res["detected"])]


def member_records(res: dict, duration_s: float, wall_s: float) -> list[dict]:
    """One record per member of a batch's steady measurement (``res`` of :func:`steady_measure`
    or :func:`flow_until_balanced`, with member_profiles), as :func:`member_rows` reads them:
    the u_top statistics, ``profiles``, ``duration_s`` (flowed), ``window_s`` (its length),
    ``wall_s`` (the batch's wall time / members) and, after :func:`flow_until_balanced`,
    ``balance`` (the momentum-balance columns)."""
    b = len(res["member_profiles"])
    window = np.broadcast_to(np.asarray(res["window_s"][1], float) - np.asarray(res["window_s"][0], float), (b,))
    out = []
    for i in range(b):
        pick = lambda k, i=i: float(np.atleast_1d(res[k])[i])  # noqa: E731
        r = dict(u_top_m_s=pick("u_top_m_s"), u_top_std_m_s=pick("u_top_std_m_s"),
                 steady=bool(np.atleast_1d(res["steady"])[i]), flowing=bool(np.atleast_1d(res["flowing"])[i]),
                 drift=pick("drift"), u_late_m_s=pick("u_late_m_s"), profiles=res["member_profiles"][i],
                 duration_s=float(res.get("flowed_s", duration_s)), window_s=float(window[i]), wall_s=wall_s / b)
        if "steady_balance" in res:
            r["balance"] = dict(mu_minus_tan_se=pick("mu_minus_tan_se"), accel_over_g_cos=pick("accel_over_g_cos"),
                                steady_balance=bool(np.atleast_1d(res["steady_balance"])[i]),
                                passed_s=float(res["passed_s"]))
        out.append(r)
    return out


def member_rows(records: list[dict], angle_deg: float, h_over_d: float, st: Settings, units, first_run: int = 0):
    """The runs.csv and local.csv rows of the packings' records at ``angle_deg`` (any engine):
    one run per packing, numbered from ``first_run``; bulk bins of the flowing ones
    (:func:`granular_jax.dem.measure.bulk`; a record without profiles has no bulk: NaN)."""
    a = float(angle_deg)
    runs, local = [], []
    for i, m in enumerate(records):
        run = first_run + i
        pr = m["profiles"]
        bk = bulk(pr, st.margin, st.phi_min) if pr is not None else dict(
            phi=np.nan, I=np.nan, mu=np.nan, n_bins=0, z_surface=np.nan, mask=np.zeros(0, bool))
        steady, flowing = m["steady"], m["flowing"]
        mu_minus_tan = float(bk["mu"] - np.tan(np.deg2rad(a)))  # NaN without bulk bins
        runs.append(dict(run=run, angle_deg=a, h_over_d=float(h_over_d), d_m=units.length,
                         u_top_m_s=m["u_top_m_s"], u_top_std_m_s=m["u_top_std_m_s"],
                         phi=bk["phi"], steady=steady, flowing=flowing, drift=m["drift"],
                         u_late_m_s=m["u_late_m_s"], I_mean=bk["I"], mu_mean=bk["mu"],
                         mu_minus_tan=mu_minus_tan,
                         steady_momentum=bool(steady and abs(mu_minus_tan) < st.momentum_tol),
                         n_bulk_bins=bk["n_bins"], h_surface_over_d=bk["z_surface"] - Z_BASE,
                         packing=i, duration_s=m["duration_s"], window_s=m["window_s"], lx_over_d=st.lx,
                         stiffness_scale=st.stiffness_scale, wall_s=m["wall_s"]))
        if "balance" in m:  # flow_until_balanced: the momentum balance of the layer
            runs[-1].update(m["balance"], steady_window_s=float(st.steady_window_s))
        runs[-1].update(m.get("extra", {}))
        if flowing and pr is not None:
            for k in np.flatnonzero(bk["mask"]):
                local.append(dict(run=run, z_over_d=float(pr["z"][k] - Z_BASE), I=float(pr["I"][k]),
                                  mu=float(pr["mu"][k]), phi=float(pr["phi"][k]),
                                  shear_rate_1_s=float(pr["shear_rate"][k] / units.time),
                                  sigma_zz_pa=float(pr["sigma_zz"][k] * units.stress),
                                  u_m_s=float(pr["u"][k] * units.velocity), steady=steady))
    return runs, local


def run_rows(res: dict, angle_deg: float, h_over_d: float, duration_s: float, wall_s: float, st: Settings, units,
             first_run: int = 0):
    """The runs.csv and local.csv rows of one steady measurement of a batch (``res`` of
    :func:`steady_measure` or :func:`flow_until_balanced`, with member_profiles) at
    ``angle_deg``: :func:`member_rows` of :func:`member_records`. wall_s: the batch's wall time."""
    return member_rows(member_records(res, duration_s, wall_s), angle_deg, h_over_d, st, units, first_run)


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
               keep=False, engine=None, packings: dict | None = None):
    """Steady runs over angles x thicknesses (see the module docstring) on ``engine`` (default
    :class:`OurEngine`).

    h_list: thicknesses [d]; angles: [deg]. The packings are prepared per h
    (:func:`granular_jax.dem.prepare.prepare_packings`), or ``packings`` = {h: [single Sims]}.
    Writes runs.csv, local.csv, flowcurve.nc to ``out`` when given (after every thickness).
    Returns (runs rows, local rows[, {h: (settled sims, the engine's state after the top
    angle, top angle)} with ``keep``]).
    """
    engine = (engine or OurEngine()).started(out)
    h_list, angles = check_grid(h_list, angles)
    st.validate()
    for h in h_list:
        check_geometry(h, st.lx)
    runs, local, kept = [], [], {}
    for h in h_list:
        sims = list(packings[h]) if packings and h in packings else prepare_packings(h, st, Material(), log=log)
        settled = [s.replace(series={}) for s in sims]
        per_angle, top = engine.ladder(settled, h, angles, st, keep=keep, progress=progress)
        for a, records in per_angle:
            r, lo = member_rows(records, a, h, st, settled[0].units, first_run=len(runs))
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
                      u_stop=STOP_U_DEM, max_duration_s=None, out=None, progress=True, engine=None):
    """DEM start and stop ramps for several packings and rates on ``engine`` (default
    :class:`OurEngine`, the engine that made ``kept``); rows in the angles.csv format.

    kept: {h: (settled single sims, the engine's state flowing at theta_top, theta_top)} as
    :func:`flow_curve` returns with ``keep=True`` (or :func:`packings_for_angles`). Start ramps
    begin at rest at ``start_theta0`` (default ``st.start_theta0_deg``; the settled packing,
    tilted at once), stop ramps from the steady flow at theta_top; each (protocol, h) runs
    packings x rates, detected over ``st.window_s``. Writes angles.csv (detected ramps) and
    angles_all.csv (all) to ``out``.
    """
    engine = (engine or OurEngine()).started(out)
    st.validate()
    rates = [float(r) for r in rates]
    check_positive("rate", rates, "deg/s")
    start_theta0 = st.start_theta0_deg if start_theta0 is None else float(start_theta0)
    rows = []
    for h, (settled, top, theta_top) in kept.items():
        d_m = settled[0].units.length
        for prot in ("start", "stop"):
            if prot == "start":
                starts, pre, span = settled, None, 90.0 - start_theta0
            else:
                starts, pre = engine.preflow(h, settled, top, theta_top, st, progress)
                span = theta_top
            dur = max_duration_s or min(60.0, span / min(rates))
            protocols = [(r, i, Protocol.start(r, u_start, start_theta0) if prot == "start"
                          else Protocol.stop(r, u_stop, theta_top)) for r in rates for i in range(len(starts))]
            res = engine.ramps(h, prot, settled, starts, protocols, dur, st, progress)
            for (r, i, _), (th, ok, extra) in zip(protocols, res):
                rows.append(dict(protocol=prot, h_over_d=float(h), d_m=d_m, rate_deg_s=r,
                                 u_t_m_s=u_start if prot == "start" else u_stop, theta_deg=th,
                                 detected=ok, packing=i,
                                 theta0_deg=start_theta0 if prot == "start" else float(theta_top),
                                 ramp_start_u_top_m_s=float(pre[i]["u"]) if prot == "stop" else float("nan"),
                                 preflow_s_used=float(pre[i]["flowed_s"]) if prot == "stop" else float("nan"),
                                 **extra))
            if out is not None:
                write_angle_tables(out, rows)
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
    pre = restart(top, stack_members([Protocol.constant(theta_top)] * b))
    pbar = Progress(desc, st.preflow_s, disable=not progress)
    pre, res = flow_until_steady(pre, st.preflow_s, window_s=st.steady_window_s, steady_tol=st.steady_tol,
                            u_flow=st.u_flow, min_s=st.preflow_min_s, on_chunk=pbar,
                            what=f"the {desc} (all members)")
    pbar.close()
    return [member(pre, i) for i in range(b)], dict(u=np.atleast_1d(res["u_top_m_s"]), flowed_s=res["flowed_s"])


def write_angle_tables(out: str, rows: list[dict]) -> dict:
    """angles_all.csv (every ramp) and angles.csv (the detected ones, checked by
    :func:`granular_jax.tables.write_angles`; not written if none) in ``out``."""
    os.makedirs(out, exist_ok=True)
    paths = dict(angles=os.path.join(out, "angles.csv"), all=os.path.join(out, "angles_all.csv"))
    write_csv(paths["all"], rows)
    det = [r for r in rows if r["detected"]]
    if det:
        write_angles_table(paths["angles"], det)
    return paths


def packings_for_angles(h_list, st: Settings = Settings(), theta_top: float | None = None, log=None,
                        engine=None, packings: dict | None = None) -> dict:
    """Settled packings (prepared per h, or ``packings`` = {h: [single Sims]}) and ``engine``'s
    flow at theta_top (default ``st.theta_top_deg``; :class:`OurEngine`: the batch flowing
    ``st.duration_s``) per h, for :func:`start_stop_angles` when no flow curve was run."""
    engine = engine or OurEngine()
    theta_top = st.theta_top_deg if theta_top is None else float(theta_top)
    kept = {}
    for h in h_list:
        check_geometry(h, st.lx)
        sims = list(packings[h]) if packings and h in packings else prepare_packings(h, st, Material(), log=log)
        settled = [s.replace(series={}) for s in sims]
        kept[h] = (settled, engine.top_flow(settled, theta_top, st), theta_top)
    return kept
