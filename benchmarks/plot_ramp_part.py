"""u_top(theta) of a DEM ramp stage still running, from its checkpoint (``benchmarks/_stages.py``).

    python benchmarks/plot_ramp_part.py docs/dem_fig3/state/h10_100_float32_stop_0.1.part.pkl \
        --out docs/dem_fig3/stop_0.1_h10_u_top.png

A stage's part file holds the sim's snapshot and the series recorded so far (u_top every block,
(chunks, blocks, members), in the sim's units); theta(t) = theta0 + theta_dot t from the
snapshot's protocol (SI: rad, rad/s, m/s), t = step dt [s]. One line per member (packing) on a log axis, with the
protocol's threshold. Prints ``key: value`` lines: the simulated time, the angle reached, and
per member the first angle at which u_top fell below the threshold, the fraction of the
samples below it since then (an intermittent arrest: > 0 and < 1), the last u_top [m/s] and
the detection angle for each trailing window of ``--windows`` (:func:`granular_jax.protocol.
first_detection`; the campaigns' is ``DETECT_WINDOW_S`` = 0.01 s), ``none`` where not detected.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", help="a stage's .part.pkl")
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
    with open(a.part, "rb") as f:
        snap, series, *_ = pickle.load(f)
    if "u_top" not in series or not len(series["u_top"]):
        print(f"error: {a.part!r} has no u_top series", file=sys.stderr)
        return 2
    units, prot, law = snap["units"], snap["protocol"], snap["law"]
    m = np.asarray(series["u_top"]).shape[-1] if np.ndim(prot.theta0) else 1
    u = np.asarray(series["u_top"], float).reshape(-1, m) * units.length / units.time  # m/s
    step = np.asarray(series["step"]).reshape(-1, m)
    t = step * np.asarray(law.dt, float).reshape(-1)[:m] * units.time  # s (the protocol is kept in SI)
    theta0, theta_dot = (np.asarray(x, float).reshape(-1)[:m] for x in (prot.theta0, prot.theta_dot))
    theta = np.rad2deg(theta0 + theta_dot * t)
    u_thr = float(np.asarray(prot.u_threshold).reshape(-1)[0])  # m/s
    stop = bool(np.asarray(prot.is_stop).reshape(-1)[0] > 0.5)
    rate = abs(float(np.rad2deg(np.asarray(prot.theta_dot).reshape(-1)[0])))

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
    from granular_jax.protocol import first_detection

    for w in windows:
        first, _ = first_detection(prot, t[:, 0], u, window_s=w)
        for j in range(m):
            print(f"packing_{j}_detected_deg_window_{w:g}_s: {'none' if first[j] < 0 else f'{theta[first[j], j]:.3f}'}")
    print(f"wrote: {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
