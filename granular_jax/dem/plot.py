"""PNG figures of a run directory: u_top(theta), u_top(t), depth profiles."""

from __future__ import annotations

import os

import numpy as np


def plot_run(run: str) -> list[str]:
    """u_top.png (u_top against theta and t) and, for a steady run, profiles.png, written
    into the run directory of ``granular-jax dem run``; returns their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_write, read_csv
    from ..params import Material
    from ..tables import read_result, read_timeseries

    out = []

    def save(fig, name):
        fig.tight_layout()
        path = os.path.join(run, name)
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
        plt.close(fig)
        out.append(path)

    d = Material().d
    res = os.path.join(run, "result.json")
    if os.path.isfile(res):  # the grain size of the run, not the default
        d = float(read_result(res).get("packing_meta", {}).get("material", {}).get("d", d))
    ts = read_timeseries(os.path.join(run, "timeseries.csv"))
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ax[0].plot(ts["theta_deg"], ts["u_top_m_s"])
    ax[0].set_xlabel("theta [deg]")
    ax[0].set_ylabel("u_top [m/s]")
    ax[1].plot(ts["t_s"], ts["u_top_m_s"])
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("u_top [m/s]")
    save(fig, "u_top.png")
    prof = os.path.join(run, "profiles.csv")
    if os.path.isfile(prof):
        pr = read_csv(prof)
        z = pr["z_m"] / d
        fig, ax = plt.subplots(1, 4, figsize=(13, 3.5), sharey=True)
        ax[0].plot(pr["u_m_s"], z)
        ax[0].set_xlabel("u [m/s]")
        ax[0].set_ylabel("z [d]")
        ax[1].plot(pr["phi"], z)
        ax[1].set_xlabel("phi (3D-equivalent)")
        ax[2].plot(pr["sigma_zz_pa"], z, label="sigma_zz")
        ax[2].plot(pr["sigma_xz_pa"], z, label="sigma_xz")
        ax[2].plot(pr["weight_above_pa"], z, "k:", label="weight above")
        ax[2].legend()
        ax[2].set_xlabel("stress [Pa]")
        ok = np.isfinite(pr["mu"]) & (pr["sigma_zz_pa"] > 0)
        ax[3].plot(pr["I"][ok], pr["mu"][ok], "o")
        ax[3].set_xlabel("I")
        ax[3].set_ylabel("mu")
        save(fig, "profiles.png")
    return out
