"""Synthetic data made by the package's own models: what the tests, the benchmarks and the shipped
tables in tests/data fit back.

- :func:`model_angles`: start/stop angles of the continuum (eqs 1-5) at given mu_s, beta;
- :func:`steady_rows`, :func:`local_rows`: runs.csv / local.csv rows of eq 6 and mu = mu_s + beta I;
- :func:`nonlocal_steady_u`, :func:`nonlocal_steady_flows`: u_top of the steady NGF flow;
- :func:`nonlocal_transient_series`: u_top(t) of NGF start and stop ramps;
- :func:`write_test_tables`: tests/data/runs.csv, local.csv and angles.csv.

SI units throughout (h [m], u [m/s], angles [deg]); grains d = 0.75 mm, phi = 0.52 (Material()).
The solves need float64 (``jax.config.update("jax_enable_x64", True)``, the caller's choice).
"""

from __future__ import annotations

import os

import jax
import numpy as np

from .calibrate import nonlocal_steady_model
from .continuum.ramps import SolverOptions, surface_velocity
from .io import write_csv
from .params import Material, Rheology
from .protocol import Protocol
from .rheology import Nonlocal, steady_surface_velocity
from .sweep import BATCH_FIELDS, solve_batch
from .tables import write_local, write_runs

NGF_TRUE = dict(mu_s=0.274, beta=0.93, A=0.48)  # the NGF parameters of the nonlocal data


def model_angles(hs=(10.0, 40.0, 120.0), rates=(1.0, 10.0), protocols=("start", "stop"), mu_s=0.3, beta=0.8,
                 options: SolverOptions = SolverOptions(n_cells=32), material: Material = Material()) -> dict:
    """Measurements made by the continuum model: theta_start (u_t = 0.1 m/s, from 8 deg) and
    theta_stop (arrest, from 24 deg) for every protocol x rate [deg/s] x h [d] (in that order).

    Returns the columns of an angles table (:data:`granular_jax.tables.ANGLES`): h_over_d, d_m,
    rate_deg_s, protocol, theta_deg [deg], u_t_m_s (NaN on stop rows); each (len(rows),)."""
    rows = [(p, r, h) for p in protocols for r in rates for h in hs]
    cols = {k: [] for k in BATCH_FIELDS}
    for prot, rate, h in rows:
        p = Protocol.make(prot, rate, 0.1 if prot == "start" else 0.0)
        for k, v in (("h", h * material.d), ("theta0", p.theta0), ("theta_dot", p.theta_dot),
                     ("u_threshold", p.u_threshold), ("is_stop", p.is_stop), ("mu_s", mu_s), ("beta", beta)):
            cols[k].append(float(v))
    th = solve_batch({k: np.asarray(v) for k, v in cols.items()}, material, options, progress=False)["theta_deg"]
    if not np.all(np.isfinite(th)):
        raise RuntimeError("a synthetic ramp never crossed its threshold")
    return dict(h_over_d=np.array([r[2] for r in rows]), d_m=np.full(len(rows), material.d),
                rate_deg_s=np.array([r[1] for r in rows]), protocol=np.array([r[0] for r in rows], dtype=object),
                theta_deg=th, u_t_m_s=np.array([0.1 if r[0] == "start" else np.nan for r in rows]))


def steady_rows(material: Material = Material()) -> list[dict]:
    """runs.csv rows: eq 6 u_top at 20-26 deg for h = 20, 30, 40 d (Rheology(): mu_s = 0.274,
    beta = 0.93; u_top_std 5 %), and one run at 14 deg that did not flow (steady=False)."""
    rows = []
    for h in (20.0, 30.0, 40.0):
        for a in np.arange(20.0, 27.0):
            u = float(steady_surface_velocity(np.deg2rad(a), h * material.d, Rheology(), material))
            rows.append(dict(run=len(rows), angle_deg=a, h_over_d=h, d_m=material.d, u_top_m_s=u,
                             u_top_std_m_s=0.05 * u, phi=0.52, steady=True))
    rows.append(dict(run=len(rows), angle_deg=14.0, h_over_d=20.0, d_m=material.d, u_top_m_s=0.0, u_top_std_m_s=0.0,
                     phi=0.52, steady=False))  # a run that did not flow: flagged, not used
    return rows


def local_rows() -> list[dict]:
    """local.csv rows: three depth bins (z/h = 0.25, 0.5, 0.75) of each flowing run of
    :func:`steady_rows`, with I = (tan theta - mu_s) / beta and mu = mu_s + beta I (eq 4)."""
    out = []
    k = 0
    for h in (20.0, 30.0, 40.0):
        for a in np.arange(20.0, 27.0):
            for z in (0.25, 0.5, 0.75):
                tan = np.tan(np.deg2rad(a))
                I = (tan - 0.274) / 0.93
                out.append(dict(run=k, z_over_d=z * h, I=I, mu=0.274 + 0.93 * I, phi=0.52))
            k += 1
    return out


def write_test_tables(directory: str) -> None:
    """tests/data's runs.csv, local.csv (:func:`steady_rows`, :func:`local_rows`) and angles.csv
    (:func:`model_angles` at mu_s = 0.3, beta = 0.8, 32 cells; h = 10, 40, 120 d; 1, 10 deg/s)."""
    write_runs(os.path.join(directory, "runs.csv"), steady_rows())
    write_local(os.path.join(directory, "local.csv"), local_rows())
    m = model_angles()
    write_csv(os.path.join(directory, "angles.csv"),
              [dict(h_over_d=h, d_m=d, rate_deg_s=r, protocol=p, theta_deg=t, u_t_m_s=0.1 if p == "start" else "")
               for h, d, r, p, t in zip(m["h_over_d"], m["d_m"], m["rate_deg_s"], m["protocol"], m["theta_deg"])])


_NGF_U = jax.jit(nonlocal_steady_model, static_argnums=(6, 7))


def nonlocal_steady_u(params: dict, angle_deg, h_m, n_cells: int = 32) -> np.ndarray:
    """Steady NGF u_top [m/s] (:func:`granular_jax.calibrate.nonlocal_steady_model`, jitted once per
    shape) at angle_deg [deg], h_m [m] (same shape, (m,)): d = 0.75 mm, phi = 0.52, t0 = 1e-3 s,
    g_min = 0 (a layer below h_stop is then exactly at rest); params: mu_s, beta, A."""
    m = np.size(h_m)
    one = lambda x: np.full(m, x)  # noqa: E731
    return np.asarray(_NGF_U(params, np.deg2rad(angle_deg), np.asarray(h_m, float), one(0.75e-3), one(0.52),
                             one(9.81), Nonlocal(g_min=0.0), n_cells))


def nonlocal_steady_flows() -> dict:
    """Steady u_top of thin layers (8-40 d, 21-26 deg: h / h_stop = 2.5-35) from the NGF model at
    :data:`NGF_TRUE`, as the ``steady`` argument of :func:`granular_jax.calibrate.calibrate`."""
    ang = np.repeat(np.arange(21.0, 27.0), 4)
    h = np.tile([8.0, 12.0, 20.0, 40.0], 6) * 0.75e-3
    return dict(angle_deg=ang, h_m=h, u_top_m_s=nonlocal_steady_u(NGF_TRUE, ang, h), d_m=0.75e-3, phi=0.52)


def nonlocal_transient_series(noise: float = 0.0, seed: int = 0, options: SolverOptions | None = None) -> list[dict]:
    """u_top(t) of a start ramp (h = 10 d, 0-1.5 s) and a stop ramp (12 d, 0-1.2 s) at 10 deg/s from
    the NGF model (Nonlocal()), 64 times each, with Gaussian noise of ``noise`` x max |u_top|;
    sigma_m_s = 5 % of max |u_top|. The ``transient`` argument of :func:`granular_jax.calibrate.calibrate`."""
    rng = np.random.default_rng(seed)
    out = []
    for prot, h, t_end in (("start", 10.0, 1.5), ("stop", 12.0, 1.2)):
        ts = np.linspace(0.0, t_end, 65)[1:]
        u = np.asarray(surface_velocity(ts, h * 0.75e-3, Protocol.make(prot, 10.0), Nonlocal(), Material(), options))
        sig = 0.05 * np.max(np.abs(u))
        out.append(dict(t_s=ts, u_top_m_s=u + noise * np.max(np.abs(u)) * rng.normal(size=u.size), h_m=h * 0.75e-3,
                        protocol=prot, rate_deg_s=10.0, sigma_m_s=sig))
    return out
