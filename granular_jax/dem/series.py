"""The recorded series of a run in SI units (:func:`series_si`)."""

from __future__ import annotations

import jax
import numpy as np

from .sim import Sim


def _tail_chunks(sim: Sim, last_s: float) -> int:
    """Index of the first recorded chunk such that the chunks from it on span more than
    ``last_s`` of simulated time (0 if the whole series does not)."""
    steps = sim.series["step"]
    dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
    end = np.asarray(steps[-1])[-1].reshape(-1)[0]
    k = len(steps) - 1
    while k > 0 and (end - np.asarray(steps[k])[0].reshape(-1)[0]) * dt_s <= last_s:
        k -= 1
    return k


def series_si(sim: Sim, last_s: float | None = None) -> dict:
    """The recorded series in SI, named as :data:`granular_jax.tables.TIMESERIES`: t_s [s],
    theta_deg [deg], u_top_m_s [m/s], ke_j [J], n_sliding, z_max_m [m] ((blocks,) arrays, or
    (blocks, batch) for a batch). ``last_s``: only the trailing chunks that cover more than
    the last ``last_s`` seconds (every sample with t >= t_end - last_s; the tests run after
    every chunk read only this, so a long stage costs time linear in its length)."""
    if not sim.series:
        return {}
    k = 0 if last_s is None else _tail_chunks(sim, float(last_s))
    s = {key: np.concatenate(v[k:], axis=0) for key, v in sim.series.items()}
    u = sim.units
    dt = np.asarray(sim.law.dt)
    t = s["step"] * (dt if not sim.batched else dt[None, :]) * u.time
    if "theta" in s:  # recorded by a driver that changes the protocol within a stage (the held erosion ramp)
        theta = np.rad2deg(s["theta"])
    else:
        p = jax.tree_util.tree_map(np.asarray, sim.protocol)
        theta = np.rad2deg(p.theta0 + p.theta_dot * t)  # Protocol.theta in numpy (no float32 rounding)
    return dict(t_s=t, theta_deg=theta, u_top_m_s=s["u_top"] * u.velocity, ke_j=s["ke"] * u.mass * u.velocity**2,
                n_sliding=s["n_sliding"], z_max_m=s["z_max"] * u.length)
