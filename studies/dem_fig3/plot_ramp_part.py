"""u_top(theta) of a DEM ramp stage still running, from its checkpoint (``granular_jax/dem/stages.py``).

    python studies/dem_fig3/plot_ramp_part.py studies/dem_fig3/state/h10_100_float32_stop_0.1.part.npz \
        --out studies/dem_fig3/stop_0.1_h10_u_top.png

A stage's part file holds the sim's snapshot and the series recorded so far; the sim is
restored from it (:func:`granular_jax.dem.stages.read_part`) and its series read in SI by
:func:`granular_jax.dem.series.series_si`, as the campaign's own detection does. One line per
member (packing) on a log axis, with the protocol's threshold. Prints ``key: value`` lines: the
simulated time, the angle reached, and per member the first angle at which u_top crossed the
threshold, the fraction of the samples past it since then (an intermittent arrest: > 0 and
< 1), the last u_top [m/s] and the detection angle for each trailing window of ``--windows``
(:func:`granular_jax.protocol.first_detection`; the campaigns' is ``DETECT_WINDOW_S`` = 0.01 s),
``none`` where not detected.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", help="a stage's .part.npz")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--windows", default="0.01,0.1,1", help="detection windows [s], comma-separated")
    a = ap.parse_args(argv)
    try:
        windows = [float(w) for w in a.windows.split(",")]
        if not all(w > 0 for w in windows):
            raise ValueError
    except ValueError:
        print(f"error: --windows must be positive seconds, comma-separated, got {a.windows!r}", file=sys.stderr)
        return 2
    if not os.path.isfile(a.part):
        print(f"error: part file {a.part!r} not found", file=sys.stderr)
        return 2
    from granular_jax.dem.stages import read_part

    sim, _, _ = read_part(a.part)
    if not len(sim.series.get("u_top", ())):
        print(f"error: {a.part!r} has no u_top series", file=sys.stderr)
        return 2
    from granular_jax.dem.series import series_si
    from granular_jax.protocol import first_detection

    si = series_si(sim)
    t, theta, u = (si[k] if si[k].ndim == 2 else si[k][:, None] for k in ("t_s", "theta_deg", "u_top_m_s"))
    m = u.shape[1]
    cols = sim.protocol.columns()
    u_thr, stop, rate = cols["u_t_m_s"], cols["protocol"] == "stop", cols["rate_deg_s"]

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    k = max(1, len(u) // 20000)
    for j in range(m):
        ax.semilogy(theta[::k, j], np.maximum(u[::k, j], 1e-6), lw=0.5, label=f"packing {j}")
    ax.axhline(u_thr, color="k", ls="--", lw=1, label=f"threshold {u_thr:g} m/s")
    if stop:
        ax.invert_xaxis()
    ax.set_xlabel(f"theta [deg] ({'stop' if stop else 'start'} ramp, {rate:g} deg/s)")
    ax.set_ylabel("u_top [m/s], one sample a block")
    t_s = float(t[-1, 0])
    ax.set_title(f"{os.path.basename(a.part)}: first {t_s:.1f} s simulated")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"simulated_s: {t_s:.3f}")
    print(f"theta_deg_reached: {theta[-1, 0]:.3f}")
    for j in range(m):
        crossed = u[:, j] < u_thr if stop else u[:, j] > u_thr
        first = int(np.argmax(crossed)) if crossed.any() else None
        print(f"packing_{j}_first_crossing_deg: {'none' if first is None else f'{theta[first, j]:.3f}'}")
        print(f"packing_{j}_fraction_crossed_since: {0.0 if first is None else float(crossed[first:].mean()):.3f}")
        print(f"packing_{j}_u_top_last_m_s: {u[-1, j]:.4g}")
    for w in windows:
        first, _ = first_detection(sim.protocol, t[:, 0], u, window_s=w)
        for j in range(m):
            print(f"packing_{j}_detected_deg_window_{w:g}_s: {'none' if first[j] < 0 else f'{theta[first[j], j]:.3f}'}")
    print(f"wrote: {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
