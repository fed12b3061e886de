"""An independent implicit NumPy solver of the same continuum model (eqs 1-5), for checks and timing.

Written separately from the diffrax solver of :mod:`granular_jax.continuum.ramps` (plain
NumPy/SciPy, fixed angle steps, detection between steps): backward Euler with the exact yield
law, solved per step by semismooth Newton on the face stresses with a banded (tridiagonal)
solve. Dimensionless units as in :mod:`granular_jax.continuum.model` (d, sqrt(d/g), rho g d).
Needs SciPy (the ``test`` extra).
"""

from __future__ import annotations

import numpy as np


def threshold_angle_numpy(h_over_d, protocol, rate_deg_s, u_threshold_m_s=0.1, mu_s=0.274, beta=0.93, phi=0.52,
                          d=0.75e-3, g=9.81, n=64, dtheta_deg=0.002, theta_limit_deg=80.0):
    """theta_start / theta_stop [deg] of a ``protocol`` ("start" from 8 deg, "stop" from steady flow at
    24 deg) ramped at rate_deg_s [deg/s], by fixed steps of dtheta_deg in the inclination; h_over_d
    (layer thickness / d), n cells; NaN if the threshold u_threshold_m_s [m/s] is not crossed by
    theta_limit_deg."""
    from scipy.linalg import solve_banded  # SciPy is an optional dependency (the test extra)

    H = float(h_over_d)
    dz = H / n
    m = np.full(n, phi * dz)
    m[-1] *= 0.5
    depth = H - (np.arange(n) + 0.5) * dz
    above = np.cumsum(m[::-1])[::-1]
    vscale, tscale = np.sqrt(g * d), np.sqrt(d / g)
    stop = protocol == "stop"
    theta = np.deg2rad(24.0 if stop else 8.0)
    rate = np.deg2rad(rate_deg_s) * tscale * (-1 if stop else 1)
    dt = np.deg2rad(dtheta_deg) / abs(rate)
    thr = max(u_threshold_m_s / vscale, 1e-10) if stop else u_threshold_m_s / vscale

    def law(tau, th):
        P = phi * np.cos(th) * depth
        nu = beta * np.sqrt(P)
        ex = np.abs(tau) - mu_s * P
        y = ex > 0
        return np.where(y, np.sign(tau) * ex / nu, 0.0), np.where(y, 1.0 / nu, 0.0), np.where(y, np.sign(tau), 0)

    tau = np.sin(theta) * above
    if stop:
        rate0, _, _ = law(tau, theta)
        u = np.cumsum(rate0) * dz
    else:
        u = np.zeros(n)
    c = dt / (m * dz)
    upper = np.r_[c[:-1], 0.0]
    lower = np.r_[0.0, c[:-1]]
    diag_a = -c - np.r_[0.0, c[:-1]]
    limit = np.deg2rad(-theta_limit_deg if stop else theta_limit_deg)
    u_prev_top = u[-1]
    while (theta > limit) if stop else (theta < limit):
        th1 = theta + rate * dt
        s = np.sin(th1)
        pattern = None
        for _ in range(n + 8):
            u1 = u + dt * s + dt / m * (np.r_[tau[1:], 0.0] - tau)
            F = np.diff(np.r_[0.0, u1]) / dz - law(tau, th1)[0]
            _, dS, pat = law(tau, th1)
            ab = np.vstack([np.r_[0.0, upper[:-1]], diag_a - dS, np.r_[lower[1:], 0.0]])
            tau = tau + solve_banded((1, 1), ab, -F)
            new_pat = law(tau, th1)[2]
            if pattern is not None and np.array_equal(new_pat, pattern):
                break
            if np.array_equal(new_pat, pat):
                break
            pattern = new_pat
        u = u + dt * s + dt / m * (np.r_[tau[1:], 0.0] - tau)
        top = u[-1]
        crossed = (top <= thr) if stop else (top >= thr)
        if crossed:
            frac = (u_prev_top - thr) / (u_prev_top - top) if u_prev_top != top else 1.0
            return np.rad2deg(theta + rate * dt * frac)
        u_prev_top, theta = top, th1
    return np.nan
