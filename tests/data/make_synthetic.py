"""Regenerate the small synthetic tables in tests/data from the package's own models:

    python tests/data/make_synthetic.py

runs.csv / local.csv: eq 6 and mu = mu_s + beta I at mu_s = 0.274, beta = 0.93 (noiseless);
angles.csv: continuum start/stop angles at mu_s = 0.3, beta = 0.8, n_cells = 32
(h = 10, 40, 120 d; 1 and 10 deg/s; u_t = 0.1 m/s; arrest).
"""

import os

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from granular_jax import Material, Protocol, Rheology, steady_surface_velocity  # noqa: E402
from granular_jax.continuum import SolverOptions  # noqa: E402
from granular_jax.io import write_csv  # noqa: E402
from granular_jax.sweep import solve_batch  # noqa: E402
from granular_jax.tables import write_local, write_runs  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    mat = Material()
    rows, loc = [], []
    k = 0
    for h in (20.0, 30.0, 40.0):
        for a in np.arange(20.0, 27.0):
            u = float(steady_surface_velocity(np.deg2rad(a), h * mat.d, Rheology(), mat))
            rows.append(dict(run=k, angle_deg=a, h_over_d=h, d_m=mat.d, u_top_m_s=u, u_top_std_m_s=0.05 * u,
                             phi=0.52, steady=True))
            for z in (0.25, 0.5, 0.75):
                tan = np.tan(np.deg2rad(a))
                I = (tan - 0.274) / 0.93
                loc.append(dict(run=k, z_over_d=z * h, I=I, mu=0.274 + 0.93 * I, phi=0.52))
            k += 1
    rows.append(dict(run=k, angle_deg=14.0, h_over_d=20.0, d_m=mat.d, u_top_m_s=0.0, u_top_std_m_s=0.0, phi=0.52,
                     steady=False))  # a run that did not flow: flagged, not used
    write_runs(os.path.join(HERE, "runs.csv"), rows)
    write_local(os.path.join(HERE, "local.csv"), loc)
    meas = [(p, r, h) for p in ("start", "stop") for r in (1.0, 10.0) for h in (10.0, 40.0, 120.0)]
    cols = {k: [] for k in ("h", "theta0", "theta_dot", "u_threshold", "is_stop", "mu_s", "beta")}
    for prot, rate, h in meas:
        p = Protocol.make(prot, rate, 0.1 if prot == "start" else 0.0)
        for kk, v in (("h", h * mat.d), ("theta0", p.theta0), ("theta_dot", p.theta_dot),
                      ("u_threshold", p.u_threshold), ("is_stop", p.is_stop), ("mu_s", 0.3), ("beta", 0.8)):
            cols[kk].append(float(v))
    th = solve_batch({kk: np.asarray(v) for kk, v in cols.items()}, mat, SolverOptions(n_cells=32), progress=False)
    write_csv(os.path.join(HERE, "angles.csv"),
              [dict(h_over_d=h, d_m=mat.d, rate_deg_s=r, protocol=p, theta_deg=t, u_t_m_s=0.1 if p == "start" else "")
               for (p, r, h), t in zip(meas, th["theta_deg"])])


if __name__ == "__main__":
    main()
