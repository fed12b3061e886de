"""Steady flow: the steady measurement, the steadiness tests and runs until steady.

:func:`steady_measure` (a fixed duration, its trailing part the window),
:func:`trailing_steady` (the drift test on the trailing window), :func:`flow_until_steady`
(until the drift test passes; raises :class:`~granular_jax.dem.errors.NotSteadyError`
past its limit), :func:`flow_until_balanced` (until the drift test and the momentum balance
|dU/dt| / (g cos theta) < momentum_tol pass), and the coarse-grained profiles of a window
(:func:`profile_edges`, :func:`window_profiles`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .driver import advance
from .errors import NotSteadyError
from .measure import (
    MOMENTUM_TOL,
    PHI_MIN,
    STEADY_TOL,
    U_FLOW,
    accel_over_g_cos,
    add_sums,
    bulk,
    ensemble_sums,
    mean_velocity,
    profile_sums_batch_jit,
    profile_sums_jit,
    profiles,
    steady_stats,
)
from .series import series_si
from .sim import Sim, first_step, steps_for


def steady_measure(sim: Sim, duration_s: float, *, transient_fraction=0.5, window_start_s: float | None = None,
                   steady_tol=STEADY_TOL, u_flow=U_FLOW, dz=1.0, sums=None, on_chunk=None) -> tuple[Sim, dict]:
    """The steady measurement: advance ``duration_s`` of simulated time at ``sim.protocol``;
    the last (1 - transient_fraction) of it is the measurement window, by time.

    u_top statistics over the window's blocks (:func:`granular_jax.dem.measure.steady_stats`:
    u_top_m_s, u_top_std_m_s, u_late_m_s, drift, flowing, steady; per member for a batch),
    ``window_s`` = (start, end) [s]. Profiles are coarse-grained over x and over snapshots
    taken after every chunk that ends in the window: ``profiles`` (for a batch the ensemble
    average over members, same L_x) and, for a batch, ``member_profiles`` (one per member),
    on bins of ``dz`` from z = 0 up to the escape bound lz - 3 (fixed by the chute, so a
    resumed measurement has the same bins), empty bins above the layer trimmed; ``sums``
    the summed snapshots. ``window_start_s`` (simulated time of the window start,
    overriding transient_fraction) and ``sums`` (profile sums so far, kept in
    ``profile_sums`` of the Sim that ``on_chunk`` sees, for checkpoints) continue an
    interrupted measurement exactly (the window and the profiles then cover the whole run,
    not only what follows the resume). Returns (the Sim at the end, the statistics)."""
    t_start = sim.time_s
    t_window = t_start + transient_fraction * float(duration_s) if window_start_s is None else float(window_start_s)
    edges = profile_edges(sim, dz)
    acc = {"sums": sums}
    n_before = 0 if window_start_s is not None else sum(len(v) for v in sim.series.get("u_top", []))

    def cb(s, ser):
        if s.time_s > t_window * (1 + 1e-12):
            f = profile_sums_batch_jit if s.batched else profile_sums_jit
            acc["sums"] = add_sums(acc["sums"], f(s.state, s.chute, s.law, edges))
        if on_chunk is not None:
            on_chunk(s.replace(profile_sums=acc["sums"]), ser)

    if duration_s > 0:
        sim = advance(sim.replace(profile_sums=None), duration_s=duration_s, on_chunk=cb)
    s = series_si(sim)
    t_rec = s["t_s"][n_before:] if s["t_s"].ndim == 1 else s["t_s"][n_before:, 0]
    i0 = n_before + int(np.searchsorted(t_rec, t_window * (1 + 1e-12), side="left"))
    res = steady_stats(s["u_top_m_s"][i0:], steady_tol, u_flow)
    res["window_s"] = (s["t_s"][i0], s["t_s"][-1])
    if acc["sums"] is not None:
        res["sums"] = sums = jax.device_get(acc["sums"])
        res.update(window_profiles(sim, sums, edges))
    return sim.replace(profile_sums=None), res


def profile_edges(sim: Sim, dz: float = 1.0):
    """The bin edges of the measured profiles: ``dz`` from z = 0 up to the escape bound lz - 3
    (fixed by the chute, so resumed and repeated measurements share their bins)."""
    nbin = int(math.ceil((sim.chute.lz - 3.0) / dz))
    return jnp.asarray(np.arange(nbin + 1) * dz, sim.state.pos.dtype)


def window_profiles(sim: Sim, sums, edges) -> dict:
    """``profiles`` (the ensemble over members for a batch) and, for a batch,
    ``member_profiles`` from summed snapshots (:func:`granular_jax.dem.measure.profiles` at
    the sim's current angle), the empty bins above the layer trimmed."""
    theta = np.deg2rad(sim.theta_deg())
    nbin = int(np.asarray(edges).shape[0]) - 1
    ens = ensemble_sums(sums) if sim.batched else sums
    mass = np.asarray(ens.mass)
    occupied = np.nonzero(mass > 1e-9 * mass.max())[0]
    keep = min(nbin, (occupied[-1] + 2) if occupied.size else 1)

    def profile(x):
        return {k: v[:keep] for k, v in profiles(x, np.asarray(edges), sim.chute.lx, theta).items()}

    out = dict(profiles=profile(ens))
    if sim.batched:
        out["member_profiles"] = [profile(jax.tree_util.tree_map(lambda a, i=i: a[i], sums))
                                  for i in range(np.asarray(sums.n).shape[0])]
    return out


def trailing_steady(sim: Sim, window_s: float, steady_tol=STEADY_TOL, u_flow=U_FLOW) -> dict:
    """The steadiness test on the trailing ``window_s`` of the recorded series: the
    statistics of :func:`granular_jax.dem.measure.steady_stats` over the blocks recorded in
    the last window_s (per member for a batch: flowing, drift between its halves <
    steady_tol), and ``drift_prev``, the relative difference of its mean u_top from the
    mean over the window before it, also < steady_tol for ``steady``; ``all_steady``
    (every member steady and the stage at least 2 window_s long) and ``window_s`` = (start,
    end) [s]."""
    s = series_si(sim, last_s=2 * float(window_s))
    t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    if t.size == 0:
        return dict(all_steady=False, drift=np.nan, u_top_m_s=np.nan, window_s=(0.0, 0.0))
    i0 = int(np.searchsorted(t, t[-1] - float(window_s), side="left"))
    ip = int(np.searchsorted(t, t[-1] - 2 * float(window_s), side="left"))
    u = s["u_top_m_s"]
    res = steady_stats(u[i0:], steady_tol, u_flow)
    # and the window before: a slow rise under fluctuations can pass one window's half test
    # by chance (measured: a thin layer passed at 0.16 m/s on its way to 0.25 m/s)
    prev = np.mean(u[ip:i0], axis=0) if i0 > ip else np.full_like(np.asarray(res["u_top_m_s"]), np.nan)
    res["drift_prev"] = np.abs(res["u_top_m_s"] - prev) / np.maximum(np.abs(res["u_top_m_s"]), 1e-12)
    res["steady"] = res["steady"] & (res["drift_prev"] < steady_tol)
    long_enough = t[-1] >= 2 * float(window_s) * (1 - 1e-9)
    res["all_steady"] = bool(long_enough and np.all(res["steady"]))
    res["window_s"] = (float(t[i0]), float(t[-1]))
    return res


def flow_until_steady(sim: Sim, max_s: float, *, window_s: float, steady_tol=STEADY_TOL, u_flow=U_FLOW,
                      min_s: float = 0.0, on_chunk=None, what: str = "the flow") -> tuple[Sim, dict]:
    """Advance ``sim`` (at its protocol, from its current time) until the steadiness test of
    :func:`trailing_steady` passes (the test of a steady run: flowing, and the means of
    u_top over the two halves of the trailing ``window_s`` differ by less than steady_tol;
    and the same for the means of the last two windows) and at least ``min_s`` has run; at
    most until ``max_s`` of stage time.
    Raises :class:`NotSteadyError` naming the limit and the last drift if it is not steady
    by then (a ramp must never start from an unsteady flow). Returns the trailing-window
    statistics plus ``u_top_m_s`` (its mean u_top, per member for a batch) and
    ``flowed_s`` (the stage time flowed), with the Sim at the end: (sim, statistics)."""
    def check(s):
        return s.time_s >= min_s * (1 - 1e-9) and trailing_steady(s, window_s, steady_tol, u_flow)["all_steady"]

    if not (sim.series and check(sim)):
        remaining = float(max_s) - sim.time_s
        if remaining > 0:
            sim = advance(sim, duration_s=remaining, on_chunk=on_chunk, stop_when=check)
    res = trailing_steady(sim, window_s, steady_tol, u_flow)
    if not (res["all_steady"] and sim.time_s >= min_s * (1 - 1e-9)):
        drift = np.atleast_1d(res["drift"])
        u = np.atleast_1d(res["u_top_m_s"])
        raise NotSteadyError(
            f"{what} at {sim.theta_deg():g} deg was not steady within its limit of {float(max_s):g} s: the drift "
            f"of u_top between the halves of the last {float(window_s):g} s is "
            f"{', '.join(f'{x:+.3g}' for x in drift)} (tolerance {steady_tol:g}), u_top "
            f"{', '.join(f'{x:.3g}' for x in u)} m/s (flowing above {u_flow:g}); raise the limit "
            f"(dem run --preflow, dem prepare --flow-s) or check that the layer flows at this angle", sim)
    res["flowed_s"] = sim.time_s
    return sim, res


def flow_until_balanced(sim: Sim, max_s: float, *, window_s: float, measure_s: float = 0.0,
                        momentum_tol=MOMENTUM_TOL, steady_tol=STEADY_TOL, u_flow=U_FLOW, dz=1.0, margin=2.0,
                        phi_min=PHI_MIN, min_s: float = 0.0, on_chunk=None,
                        carry: dict | None = None) -> tuple[Sim, dict]:
    """Advance ``sim`` (at its protocol, from its current time) until every member is steady
    by the drift test of :func:`trailing_steady` over the trailing ``window_s`` *and* by the
    layer's momentum balance over the same window, |dU/dt| / (g cos theta) < momentum_tol,
    U(t) the mass-weighted mean downslope velocity of the snapshots taken after every chunk
    (least-squares slope), i.e. |tan theta - mu_base| with mu_base the base's shear/normal
    force ratio; at least ``min_s``, at most ``max_s`` of stage time. Then, if it passed and
    ``measure_s`` > 0, it flows on for ``measure_s`` and measures over that (else over the
    trailing window_s). It does not raise: a run not steady by ``max_s`` is returned flagged
    (a flow curve keeps it).

    ``carry``: a dict that holds the run's state besides ``sim`` (the profile snapshots of the
    trailing window; once the test has passed, the stage time it passed at): keep it with a
    checkpoint of ``sim`` taken in ``on_chunk`` and pass both back to resume the run there; the
    resumed run ends as the uninterrupted one (the same chunks from the same state).

    Why not the bulk |<mu> - tan theta| < momentum_tol as the test: at h = 10 d, L_x = 40 d
    (``studies/dem_mu_noise/dem_mu_noise.py``, studies/dem_mu_noise/mu_noise_h10.txt) the bulk mean mu of
    one member fluctuates by 0.024 over 0.5 s windows and 0.010 over 2 s, so that test would
    pass or fail by chance; dU/dt / (g cos theta) fluctuates by 0.0015 and 0.00013. The bulk
    mu is reported with its standard error.

    Returns the window's u_top statistics (:func:`trailing_steady`), ``profiles`` /
    ``member_profiles`` (:func:`window_profiles`), per member for a batch: ``mu_minus_tan``
    (bulk, :func:`granular_jax.dem.measure.bulk`, ``margin`` [d], ``phi_min``) and
    ``mu_minus_tan_se`` (from four sub-windows), ``accel_over_g_cos`` (dU/dt / (g cos theta)
    over the window), ``steady_balance`` (steady by both tests); ``window_s`` = (start, end),
    ``flowed_s``, ``passed_s`` (stage time at which the test passed, NaN if it did not).
    Returns (the Sim at the end, the statistics)."""
    edges = profile_edges(sim, dz)
    f = profile_sums_batch_jit if sim.batched else profile_sums_jit
    carry = {} if carry is None else carry
    snaps = carry.setdefault("snaps", [])  # (chunk end time [s], profile sums of the state there)
    theta = np.deg2rad(sim.theta_deg())
    tan, tu = float(np.tan(theta)), sim.units.time
    keep_s = max(float(window_s), float(measure_s))

    def stats(s, w, with_profiles=True):
        tr = trailing_steady(s, w, steady_tol, u_flow)
        ws = tr["window_s"][1] - float(w)
        inside = [(t, x) for t, x in snaps if t > ws * (1 + 1e-12)]
        nan = np.full(np.shape(tr["u_top_m_s"]), np.nan)
        if len(inside) < 2:
            return tr, None, dict(mu_minus_tan=nan, mu_minus_tan_se=nan, accel_over_g_cos=nan)
        accel = accel_over_g_cos([t / tu for t, _ in inside], [mean_velocity(x) for _, x in inside], theta)
        if not with_profiles:
            return tr, None, dict(accel_over_g_cos=accel)
        one = (lambda v: v) if s.batched else (lambda v: v[0])  # noqa: E731

        def mu_tan(xs):
            pr = window_profiles(s, functools.reduce(add_sums, xs), edges)
            return pr, np.array([bulk(p, margin, phi_min)["mu"] - tan
                                 for p in (pr["member_profiles"] if s.batched else [pr["profiles"]])])

        xs = [x for _, x in inside]
        pr, mmt = mu_tan(xs)
        parts = np.array_split(np.arange(len(xs)), 4)
        sub = np.array([mu_tan([xs[i] for i in g])[1] for g in parts if len(g)])
        se = sub.std(axis=0, ddof=1) / np.sqrt(len(sub)) if len(sub) > 1 else np.full(mmt.shape, np.nan)
        return tr, pr, dict(mu_minus_tan=one(mmt), mu_minus_tan_se=one(se), accel_over_g_cos=accel)

    def cb(s, ser):
        snaps.append((s.time_s, jax.device_get(f(s.state, s.chute, s.law, edges))))
        while len(snaps) > 1 and snaps[1][0] <= s.time_s - keep_s:
            snaps.pop(0)  # older than any window (one kept: the edge chunk)
        if on_chunk is not None:
            on_chunk(s, ser)

    def check(s):
        if s.time_s < min_s * (1 - 1e-9):
            return False
        tr, _, m = stats(s, window_s, with_profiles=False)
        return bool(tr["all_steady"] and np.all(np.abs(m["accel_over_g_cos"]) < momentum_tol))

    if "passed_s" not in carry:  # else resumed in the measurement
        remaining = float(max_s) - sim.time_s
        if remaining > 0 and not (snaps and check(sim)):  # (resumed at the chunk that passed: no more)
            sim = advance(sim, duration_s=remaining, on_chunk=cb, stop_when=check)
        passed = bool(snaps) and check(sim)
        carry["passed_s"] = sim.time_s if passed else float("nan")
        carry["measure_end_step"] = first_step(sim) + steps_for(sim, measure_s)
    passed_s = carry["passed_s"]
    passed = not np.isnan(passed_s)
    w = float(window_s)
    if passed and measure_s > 0:
        left = carry["measure_end_step"] - first_step(sim)
        if left > 0:
            dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
            sim = advance(sim, duration_s=(left - 0.5) * dt_s, on_chunk=cb)  # (ceil: exactly `left` steps)
        w = float(measure_s)
    res, pr, m = stats(sim, w)
    if pr is not None:
        res.update(pr)
    res.update(m)
    long_enough = res["window_s"][1] >= 2 * w * (1 - 1e-9)
    res["steady_balance"] = (np.asarray(res["steady"]) & (np.abs(m["accel_over_g_cos"]) < momentum_tol)
                             & long_enough & passed)
    res["window_s"] = (res["window_s"][1] - w, res["window_s"][1])
    res["flowed_s"], res["passed_s"] = sim.time_s, passed_s
    return sim, res
