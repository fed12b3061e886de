"""PNG figures of a run directory: u_top(theta), u_top(t), depth profiles; for an erosion run
(an open chute) the spatio-temporal surface velocity (the paper's Fig. 5c) and the deposit."""

from __future__ import annotations

import os

import numpy as np

from ..io import atomic_write, read_csv
from ..params import Material
from ..tables import read_result, read_timeseries


def plot_run(run: str) -> list[str]:
    """u_top.png (u_top against theta and t) and, for a steady run, profiles.png, for an
    erosion run erosion.png, written into the run directory of ``granular-jax dem run``;
    returns their paths."""
    import matplotlib  # imported on use: a heavy dependency that only plotting needs
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    xt_path = os.path.join(run, "surface_xt.csv")
    if os.path.isfile(xt_path) and os.path.isfile(res):
        save(_erosion_figure(plt, read_csv(xt_path), ts, read_result(res), d), "erosion.png")
    return out


def _erosion_figure(plt, xt, ts, res, d):
    """(a) theta and the camera's u_top against t; (b) the surface velocity along the chute
    against t (x from the upper wall, t upwards: Fig. 5c); (c) the thickness along the chute
    at t = 0, at detection and at the end."""
    x = np.asarray(res["x_bins_m"]) / d
    n = len(x)
    t = xt["t_s"]
    u = np.stack([xt[f"u_x{k}_m_s"] for k in range(n)], 1)
    h = np.stack([xt[f"h_x{k}_over_d"] for k in range(n)], 1)
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ax[0].plot(ts["t_s"], ts["theta_deg"], "k")
    ax[0].set_xlabel("t [s]")
    ax[0].set_ylabel("theta [deg]")
    a2 = ax[0].twinx()
    a2.plot(ts["t_s"], ts["u_top_m_s"], "C0")
    a2.set_ylabel("camera u_top [m/s]", color="C0")
    for key, style in (("t_start_s", "C1--"), ("t_stop_s", "C3--")):
        if res.get(key) is not None:
            ax[0].axvline(res[key], color=style[:2], ls="--", label=key)
    if any(res.get(k) is not None for k in ("t_start_s", "t_stop_s")):
        ax[0].legend(loc="lower right")
    else:
        ax[0].set_title("not detected (u_t not reached)", fontsize=9)
    dx = x[1] - x[0] if n > 1 else 1.0
    im = ax[1].pcolormesh(np.concatenate([x - dx / 2, [x[-1] + dx / 2]]), t, u[:-1], shading="flat", cmap="viridis")
    fig.colorbar(im, ax=ax[1], label="surface velocity [m/s]")
    cam, w = res["camera_m"] / d, res["window_m"] / d
    for xx in (cam - w / 2, cam + w / 2):
        ax[1].axvline(xx, color="w", ls=":")
    if res.get("t_start_s") is not None:
        ax[1].axhline(res["t_start_s"], color="w", ls="--")
    ax[1].set_xlabel("x from the upper wall [d] (open end at the right)")
    ax[1].set_ylabel("t [s]")
    i0 = int(np.searchsorted(t, res["t_start_s"])) if res.get("t_start_s") is not None else None
    ax[2].plot(x, h[0], "k-o", label="t = 0")
    if i0 is not None and i0 < len(t):
        ax[2].plot(x, h[i0], "C1-o", label="detection")
    ax[2].plot(x, h[-1], "C3-o", label=f"end (t = {t[-1]:.2f} s)")
    ax[2].set_xlabel("x [d]")
    ax[2].set_ylabel("h [d]")
    ax[2].legend()
    return fig
