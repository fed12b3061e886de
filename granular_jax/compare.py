"""DEM against continuum start/stop angles (the paper's central comparison, Fig. 3 with markers).

The DEM angles come as an ``angles.csv`` table, the same format the debias fit reads
(:data:`granular_jax.tables.ANGLES`: one row per run, ``protocol, h_over_d (with d_m) or h_m,
rate_deg_s, theta_deg, u_t_m_s``); repeated packings are rows with the same protocol, h and rate.
The continuum is swept on a fine h grid at the same rates and thresholds, with the rheology
given (e.g. calibrated against DEM flow curves). Stop thresholds: the DEM's (7e-4 m/s in the
paper) is used for the continuum too, so both detect the same event. The ramps' initial
angles (``theta0_deg``, default 8 deg for start and 24 deg for stop rows) are the DEM's too:
a start ramp tilted at once to above its quasi-static start angle flows from t = 0.
"""

from __future__ import annotations

import numpy as np

from .params import Material, Rheology
from .protocol import START_THETA0_DEG, STOP_THETA0_DEG
from .sweep import sweep
from .tables import read_angles


def ramp_origin(m: dict, protocol: str) -> float:
    """The one initial angle [deg] of the table's ``protocol`` rows (some exist; an error if
    they differ)."""
    sel = m["is_stop"] == (protocol == "stop")
    th0 = np.unique(np.round(m["theta0_deg"][sel], 9))
    if th0.size > 1:
        raise ValueError(f"angles: the {protocol} rows must share one theta0_deg, got {th0.tolist()}")
    return float(th0[0])


def group_angles(m: dict) -> list[dict]:
    """Mean and standard deviation over packings of each (protocol, h, rate, threshold)."""
    keys = sorted({(bool(s), round(float(h / d), 6), float(r), float(u))
                   for s, h, d, r, u in zip(m["is_stop"], m["h_m"], m["d_m"], m["rate_deg_s"], m["u_t_m_s"])})
    out = []
    for is_stop, h_over_d, rate, ut in keys:
        sel = ((m["is_stop"] == is_stop) & np.isclose(m["h_m"] / m["d_m"], h_over_d) & (m["rate_deg_s"] == rate)
               & (m["u_t_m_s"] == ut))
        th = m["theta_deg"][sel]
        out.append(dict(protocol="stop" if is_stop else "start", h_over_d=h_over_d, rate_deg_s=rate, u_t_m_s=ut,
                        mean=float(th.mean()), std=float(th.std(ddof=1)) if th.size > 1 else 0.0, n=int(th.size)))
    return out


def hysteresis_groups(m: dict, groups: list[dict]) -> list[dict]:
    """The apparent hysteresis theta_start - theta_stop [deg] of each (h, rate) with both
    protocols, start rows at the smallest start threshold: one group (protocol
    ``hysteresis``, u_t_m_s that threshold). Where the table's ``packing`` column pairs runs
    (a start and a stop row of the same packing), mean and sample std over those pairs
    (``paired`` true, n pairs); otherwise the difference of the two groups' means with their
    stds added in quadrature (independent runs; n the smaller count). Groups with
    ``theta_continuum_deg`` give it the continuum's start minus stop angle."""
    out = []
    starts = [g for g in groups if g["protocol"] == "start"]
    if not starts:
        return out
    ut = min(g["u_t_m_s"] for g in starts)
    h_over_d = m["h_m"] / m["d_m"]
    for st in (g for g in starts if g["u_t_m_s"] == ut):
        sp = next((g for g in groups if g["protocol"] == "stop" and g["h_over_d"] == st["h_over_d"]
                   and g["rate_deg_s"] == st["rate_deg_s"]), None)
        if sp is None:
            continue
        at = np.isclose(h_over_d, st["h_over_d"]) & (m["rate_deg_s"] == st["rate_deg_s"])
        is_start, is_stop = at & ~m["is_stop"] & (m["u_t_m_s"] == ut), at & m["is_stop"]
        start_of = {p: t for p, t in zip(m["packing"][is_start], m["theta_deg"][is_start]) if np.isfinite(p)}
        pairs = np.array([start_of[p] - t for p, t in zip(m["packing"][is_stop], m["theta_deg"][is_stop])
                          if p in start_of])
        if pairs.size:
            mean, std, n = float(pairs.mean()), float(pairs.std(ddof=1)) if pairs.size > 1 else 0.0, int(pairs.size)
        else:
            mean, std, n = st["mean"] - sp["mean"], float(np.hypot(st["std"], sp["std"])), min(st["n"], sp["n"])
        out.append(dict(protocol="hysteresis", h_over_d=st["h_over_d"], rate_deg_s=st["rate_deg_s"], u_t_m_s=ut,
                        mean=mean, std=std, n=n, paired=bool(pairs.size)))
        if "theta_continuum_deg" in st:
            out[-1]["theta_continuum_deg"] = st["theta_continuum_deg"] - sp["theta_continuum_deg"]
    return out


def compare(angles_path: str, rheology: Rheology = Rheology(), material: Material = Material(),
            h_grid=None, progress=None):
    """Continuum predictions beside grouped DEM angles.

    Returns (groups, ds): ``groups`` lists each DEM group with ``theta_continuum_deg`` added,
    then the apparent hysteresis of each (h, rate) with both protocols
    (:func:`hysteresis_groups`; its continuum value the difference of the continuum's angles);
    ``ds`` is the continuum sweep (at the DEM's rates, first start threshold, and stop threshold)
    on ``h_grid`` (default: 4 d to 1.2 x the thickest DEM layer).
    """
    m = read_angles(angles_path)
    groups = group_angles(m)
    rates = sorted({g["rate_deg_s"] for g in groups})
    starts = [g for g in groups if g["protocol"] == "start"]
    stops = [g for g in groups if g["protocol"] == "stop"]
    uts = sorted({g["u_t_m_s"] for g in starts}) or [0.1]
    u_stop = stops[0]["u_t_m_s"] if stops else 0.0
    if len({g["u_t_m_s"] for g in stops}) > 1:
        raise ValueError("angles: stop rows must share one threshold u_t_m_s")
    hmax = max(g["h_over_d"] for g in groups)
    hs = np.unique(np.r_[np.linspace(4.0, 1.2 * hmax, 16), [g["h_over_d"] for g in groups]]) if h_grid is None \
        else np.asarray(h_grid, dtype=float)
    protocols = tuple(p for p, rows in (("start", starts), ("stop", stops)) if rows)
    th0 = {p: ramp_origin(m, p) for p in protocols}
    ds = sweep(hs, rates, uts, protocols, mu_s=rheology.mu_s, beta=rheology.beta, u_stop=u_stop,
               material=material, progress=progress, start_theta0_deg=th0.get("start", START_THETA0_DEG),
               stop_theta0_deg=th0.get("stop", STOP_THETA0_DEG))
    for g in groups:
        sel = dict(h_over_d=g["h_over_d"], rate_deg_s=g["rate_deg_s"])
        if g["protocol"] == "start":
            sel["u_t_m_s"] = g["u_t_m_s"]
            g["theta_continuum_deg"] = float(ds.theta_start.sel(sel, method="nearest").squeeze())
        else:
            g["theta_continuum_deg"] = float(ds.theta_stop.sel(sel, method="nearest").squeeze())
    return groups + hysteresis_groups(m, groups), ds
