"""Every figure of the package: the paper's continuum figures (Figs. 2, 3, 4) from ``sweep``
datasets and ``history`` dicts, and the figures of ``granular-jax calibrate``, ``debias`` and ``erosion``.

Each figure is a :class:`matplotlib.figure.Figure` written with ``savefig`` (Agg, chosen by the
file format): no pyplot, so importing this module sets no matplotlib backend or global state."""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from .calibrate import steady_model
from .debias import model_curves
from .io import atomic_write
from .protocol import START_THETA0_DEG, STOP_THETA0_DEG

RATE_COLOURS = {0.1: "tab:blue", 1.0: "tab:orange", 10.0: "tab:green"}


def _colour(rate, i):
    return RATE_COLOURS.get(float(rate), f"C{i}")


def _save(fig, path):
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight", format="png"))


def _mark_h_c(ax, ds, i_rate, colour, hmax):
    """Triangles on the h axis: filled for eq 9 with theta_dot in rad/s (the consistent
    form), open for the paper's reading (theta_dot entered in deg/s)."""
    for var, face in (("h_c_over_d", colour), ("h_c_over_d_deg_reading", "none")):
        hc = float(ds[var].isel(rate_deg_s=i_rate, mu_s=0, beta=0))
        if hc <= hmax:
            ax.plot([hc], [0.0], marker="^", ms=9, mfc=face, mec=colour, clip_on=False,
                    transform=ax.get_xaxis_transform(), zorder=5)


def figure3(ds, path, dem=None):
    """Starting, stopping angles and apparent hysteresis against h/d (paper Fig. 3).

    Solid: transient continuum per rate; dashed: quasi-static (eq 7 with the dataset's
    first u_t; arctan mu_s). Triangles on the axis: h_c of eq 9, filled = theta_dot in
    rad/s, open = theta_dot entered in deg/s (the paper's reading). ``dem``: groups of
    :func:`granular_jax.compare.compare` drawn as markers (mean +- std), its ``hysteresis``
    groups in the third panel.
    """
    h = ds["h_over_d"].values
    have_start, have_stop = "theta_start" in ds, "theta_stop" in ds
    panels = [p for p, ok in (("start", have_start), ("stop", have_stop), ("hysteresis", have_start and have_stop))
              if ok]
    fig = Figure(figsize=(4.6 * len(panels), 4.0))
    axes = fig.subplots(1, len(panels), squeeze=False)
    axes = axes[0]
    hmax = float(h.max()) * 1.02
    for ax, panel in zip(axes, panels):
        for i, rate in enumerate(ds["rate_deg_s"].values):
            c = _colour(rate, i)
            if panel == "start":
                y = ds["theta_start"].isel(rate_deg_s=i, u_t_m_s=0, mu_s=0, beta=0).values
            elif panel == "stop":
                y = ds["theta_stop"].isel(rate_deg_s=i, mu_s=0, beta=0).values
            else:
                y = (ds["theta_start"].isel(rate_deg_s=i, u_t_m_s=0, mu_s=0, beta=0).values
                     - ds["theta_stop"].isel(rate_deg_s=i, mu_s=0, beta=0).values)
            ax.plot(h, y, "-", color=c, lw=2, label=f"{rate:g} deg/s")
            _mark_h_c(ax, ds, i, c, hmax)
        if panel == "start":
            ax.plot(h, ds["theta_start_qs"].isel(u_t_m_s=0, mu_s=0, beta=0).values, "k--", label="quasi-static (eq 7)")
            ax.set_ylabel(r"$\theta_{start}$ [deg]")
            ax.set_title(f"a) start, $u_t$ = {float(ds['u_t_m_s'][0]):g} m/s")
        elif panel == "stop":
            ax.axhline(float(ds["theta_stop_qs"][0]), color="k", ls="--", label=r"quasi-static $\arctan\mu_s$")
            ax.axhline(0.0, color="0.7", lw=0.8)
            ax.set_ylabel(r"$\theta_{stop}$ [deg]")
            ax.set_title(f"b) stop, $u_t$ = {ds.attrs.get('u_stop_m_s', 0.0):g} m/s")
        else:
            qs = ds["theta_start_qs"].isel(u_t_m_s=0, mu_s=0, beta=0).values - float(ds["theta_stop_qs"][0])
            ax.plot(h, qs, "k--", label="quasi-static")
            ax.set_ylabel(r"$\Delta\theta = \theta_{start} - \theta_{stop}$ [deg]")
            ax.set_title("c) apparent hysteresis")
        if dem is not None:
            _overlay_dem(ax, dem, panel)
        ax.set_xlabel("h / d")
        ax.set_xlim(0, hmax)
        ax.grid(alpha=0.3)
    # panel a's entries, and DEM markers that only another panel has (e.g. a stop-only rate)
    entries = {}  # label -> handle
    for i, ax in enumerate(axes):
        for hnd, lab in zip(*ax.get_legend_handles_labels()):
            if i == 0 or lab.startswith("DEM "):
                entries.setdefault(lab, hnd)
    axes[0].legend(list(entries.values()), list(entries), fontsize=8, loc="best")
    fig.text(0.01, -0.04, r"$\blacktriangle$ $h_c$ of eq 9 with $\dot\theta$ in rad/s;  $\triangle$ $h_c$ with "
             r"$\dot\theta$ entered in deg/s (the paper's Fig. 3 reading). Markers beyond the axis are omitted.",
             fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _overlay_dem(ax, dem, panel):
    """DEM markers: dem is a list of dicts with protocol (start, stop, hysteresis), h_over_d,
    rate_deg_s, mean, std."""
    for i, rate in enumerate(sorted({r["rate_deg_s"] for r in dem})):
        rows = [r for r in dem if r["rate_deg_s"] == rate and r["protocol"] == panel]
        if rows:
            ax.errorbar([r["h_over_d"] for r in rows], [r["mean"] for r in rows], [r["std"] for r in rows],
                        fmt="o", color=_colour(rate, i), mfc="white", capsize=3, label=f"DEM {rate:g} deg/s")


def figure4(ds, path):
    """theta_start against h/d for several thresholds u_t at one rate (paper Fig. 4)."""
    h = ds["h_over_d"].values
    fig = Figure(figsize=(5.2, 4.0))
    ax = fig.subplots()
    for j, ut in enumerate(ds["u_t_m_s"].values):
        y = ds["theta_start"].isel(rate_deg_s=0, u_t_m_s=j, mu_s=0, beta=0).values
        ax.plot(h, y, "-", color=f"C{j}", lw=2, label=f"$u_t$ = {ut:g} m/s")
        ax.plot(h, ds["theta_start_qs"].isel(u_t_m_s=j, mu_s=0, beta=0).values, ":", color=f"C{j}", lw=1)
    ax.axhline(float(ds["theta_stop_qs"][0]), color="k", ls="--", label=r"quasi-static, $u_t$ = 0")
    ax.set_xlabel("h / d")
    ax.set_ylabel(r"$\theta_{start}$ [deg]")
    ax.set_title(f"start at {float(ds['rate_deg_s'][0]):g} deg/s (dotted: eq 7 per $u_t$)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def figure2(histories, qs, path, profile_deg=20.0):
    """Flow development at h fixed (paper Fig. 2).

    histories: {("start" | "stop", rate): dict from ``continuum.history``}; qs: dict with
    ``theta_deg``, ``u_top_m_s`` (eq 6 at the surface) and ``z_m``, ``u_profile_m_s`` (eq 6
    at profile_deg). Rows: start (a-c), stop (d-f); columns: u(z) at profile_deg, u_top(theta),
    u_top(t). For the start, t = 0 where theta = arctan(mu_s); for the stop, at the initial
    steady state.
    """
    fig = Figure(figsize=(13, 7.5))
    axes = fig.subplots(2, 3)
    rates = sorted({k[1] for k in histories})
    for row, prot in enumerate(("start", "stop")):
        ax_p, ax_th, ax_t = axes[row]
        for i, rate in enumerate(rates):
            hist = histories.get((prot, rate))
            if hist is None:
                continue
            c = _colour(rate, i)
            if "u_profile_m_s" in hist:
                ax_p.plot(hist["u_profile_m_s"], hist["z_m"] / qs["d_m"], color=c, lw=2, label=f"{rate:g} deg/s")
            ax_th.plot(hist["theta_deg"], hist["u_top_m_s"], color=c, lw=2)
            t = hist["t_s"] - (hist["t_qs_s"] if prot == "start" else 0.0)
            ax_t.plot(t, hist["u_top_m_s"], color=c, lw=2)
        ax_p.plot(qs["u_profile_m_s"], qs["z_m"] / qs["d_m"], "k--", label="quasi-static (eq 6)")
        th = qs["theta_deg"]
        keep = th >= START_THETA0_DEG if prot == "start" else th <= STOP_THETA0_DEG
        ax_th.plot(th[keep], qs["u_top_m_s"][keep], "k--")
        if prot == "start":
            ax_t.set_xlim(left=-5.0)
        ax_p.set_xlabel("u [m/s]")
        ax_p.set_ylabel("z / d")
        ax_p.set_title(f"{'ad'[row]}) profile at θ = {profile_deg:g}°, {prot}")
        ax_th.set_xlabel("θ [deg]")
        ax_th.set_ylabel(r"$u_{top}$ [m/s]")
        ax_th.set_title(f"{'be'[row]}) {prot}: $u_{{top}}$ against θ")
        ax_t.set_xlabel("t [s]" + (r" (0 at θ = arctan $\mu_s$)" if prot == "start" else " (0 at steady state)"))
        ax_t.set_ylabel(r"$u_{top}$ [m/s]")
        ax_t.set_title(f"{'cf'[row]}) {prot}: $u_{{top}}$ against t")
        for ax in (ax_p, ax_th, ax_t):
            ax.grid(alpha=0.3)
        ax_p.legend(fontsize=8)
    fig.suptitle(f"h = {qs['h_over_d']:g} d", y=1.0)
    fig.tight_layout()
    _save(fig, path)


def calibration_figure(res, steady, local, path) -> None:
    """A calibration (``granular-jax calibrate``): mu against I with mu_s + beta I (left);
    u_top against angle per thickness with eq 6 at the fitted parameters (right).

    res: :class:`granular_jax.fitting.FitResult`; steady: the steady data
    (:func:`granular_jax.tables.steady_data`); local: dict(I=, mu=) or None.
    """
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    ax = axes[0]
    if local is not None and len(local["I"]):
        ax.plot(local["I"], local["mu"], ".", ms=3, color="0.5", label="data")
        ii = np.linspace(0, float(np.max(local["I"])), 50)
        ax.plot(ii, res.mu_s + res.beta * ii, "r-", label=f"{res.mu_s:.3f} + {res.beta:.3f} I")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no local (I, mu) data", ha="center", transform=ax.transAxes)
    ax.set_xlabel("I")
    ax.set_ylabel("mu")
    ax = axes[1]
    hd = np.round(steady["h_m"] / steady["d_m"], 6)
    params = dict(mu_s=res.mu_s, beta=res.beta)
    if "phi" in res.values:
        params["phi"] = res.phi
    for i, h in enumerate(sorted(set(hd.tolist()))):
        s = hd == h
        c = colormaps["viridis"](i / max(1, len(set(hd.tolist())) - 1) * 0.85)
        ax.plot(steady["angle_deg"][s], steady["u_top_m_s"][s], "o", color=c, label=f"h = {h:g} d")
        a = np.linspace(steady["angle_deg"][s].min() - 1, steady["angle_deg"][s].max() + 1, 60)
        dd, ph = float(steady["d_m"][s][0]), float(steady["phi"][s][0])
        u = np.asarray(steady_model(params, np.deg2rad(a), h * dd, dd, ph))
        ax.plot(a, u, "-", color=c)
    ax.set_xlabel("angle [deg]")
    ax.set_ylabel("u_top [m/s]")
    ax.legend(fontsize=8)
    ax.set_title("lines: eq 6 with the fitted mu_s, beta", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))


def debias_figure(result, path: str, curves: dict | None = None) -> None:
    """``granular-jax debias``: measured angles (a :class:`granular_jax.debias.DebiasResult`)
    against h/d per rate with the fitted transient curves (solid) and the
    quasi-static ones (dashed), as in the paper's Figs. 3 and 6a."""
    curves = model_curves(result) if curves is None else curves
    r = result.rows
    rates = sorted(set(float(a) for a in r["rate_deg_s"]))
    colors = {a: colormaps["viridis"](i / max(1, len(rates) - 1) * 0.85) for i, a in enumerate(rates)}
    fig = Figure(figsize=(6.4, 4.6))
    ax = fig.subplots()
    hd = r["h_m"] / r["d_m"]
    for prot, marker in (("start", "^"), ("stop", "v")):
        sel = r["is_stop"] == (prot == "stop")
        for a in rates:
            s = sel & (r["rate_deg_s"] == a)
            if s.any():
                ax.errorbar(hd[s], r["theta_deg"][s], yerr=r["theta_std_deg"][s] if np.any(r["theta_std_deg"][s] != 1)
                            else None, fmt=marker, color=colors[a], ms=6, mfc="none" if prot == "stop" else colors[a],
                            label=f"{prot}, {a:g} deg/s")
    qs_done = set()
    for (prot, rate, ut), c in curves.items():
        ax.plot(c["h_over_d"], c["theta_deg"], "-", color=colors[rate], lw=1.2)
        key = (prot, ut)
        if key not in qs_done:
            ax.plot(c["h_over_d"], c["theta_qs_deg"], "--", color="0.4", lw=1)
            qs_done.add(key)
    ax.axhline(result.theta_repose_deg, color="k", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("h / d")
    ax.set_ylabel("angle [deg]")
    ax.set_title(f"mu_s = {result.mu_s:.4f} +- {result.mu_s_stderr:.2g}, beta = {result.beta:.3f} +- "
                 f"{result.beta_stderr:.2g}\narctan(mu_s) = {result.theta_repose_deg:.2f} +- "
                 f"{result.theta_repose_stderr_deg:.2f} deg (dotted); dashed: quasi-static (eqs 6, 7)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, format="png"))


# -------------------------------------------------------------------------------- the open chute (issue 11)


def figure6(rows: dict, path: str) -> None:
    """The laboratory protocol from the continuum open chute (paper Fig. 6), from
    ``continuum.erosion.erosion_sweep`` rows (or erosion.csv read back).

    a) theta_start (filled) and h_stop (open, right axis) against h_start per rate, at the
    largest u_t; b) h_start and h_stop against u_t, the bar is the erosion Delta h, per h_start
    at the fastest rate; c) Delta h against h_start per rate (largest u_t); d) Delta h against
    u_t per h_start (fastest rate). Dashed/dotted grey: the quasi-static protocol (eq 7, then
    kinematic-wave drainage; no inertia, any rate) where the rows carry it; with the rows'
    ``friction`` "pouliquen", arctan mu_s(h_start) and the deposit h_stop(theta_start). Runs that were never
    detected (the window drained first) or never stopped are left out and counted in the title.
    """
    r = {k: np.asarray(v) for k, v in rows.items()}
    h, rate, ut = r["h_start_over_d"], r["rate_deg_s"], r["u_t_m_s"]
    rates, uts, hs = np.unique(rate), np.unique(ut), np.unique(h)
    ok = np.isfinite(r["theta_start_deg"]) & np.isfinite(r["h_stop_over_d"])
    qs = "theta_start_qs_deg" in r
    fig = Figure(figsize=(10.5, 8.0))
    ax = fig.subplots(2, 2)
    (a, b), (c, dd) = ax
    a2 = a.twinx()
    u_max, r_max = uts.max(), rates.max()
    for i, rt in enumerate(rates):
        col = _colour(rt, i)
        s = (rate == rt) & (ut == u_max)
        o = np.argsort(h[s])
        a.plot(h[s][o], r["theta_start_deg"][s][o], "o-", color=col, label=rf"$\theta_{{start}}$, {rt:g} deg/s")
        a2.plot(h[s][o], r["h_stop_over_d"][s][o], "o--", color=col, mfc="white", label=rf"$h_{{stop}}$, {rt:g} deg/s")
        c.plot(h[s][o], r["delta_h_over_d"][s][o], "o-", color=col, label=f"{rt:g} deg/s")
    if qs:
        s = (rate == rates[0]) & (ut == u_max)
        o = np.argsort(h[s])
        pf = "friction" in r and str(r["friction"][0]) == "pouliquen"
        a.plot(h[s][o], r["theta_start_qs_deg"][s][o], "-", color="0.5", lw=1,
               label=r"$\arctan \mu_s(h)$" if pf else "quasi-static (eq 7)")
        a2.plot(h[s][o], r["h_stop_qs_over_d"][s][o], ":", color="0.5", lw=1.2,
                label=r"$h_{stop}(\theta_{start})$" if pf else "quasi-static + kinematic wave")
        c.plot(h[s][o], (h - r["h_stop_qs_over_d"])[s][o], ":", color="0.5", lw=1.2, label="quasi-static")
    a.set_xlabel(r"$h_{start}$ / d")
    a.set_ylabel(r"$\theta_{start}$ [deg]")
    a2.set_ylabel(r"$h_{stop}$ / d")
    a.set_title(f"a) $u_t$ = {u_max:g} m/s", fontsize=10)
    lines = a.get_legend_handles_labels()[0] + a2.get_legend_handles_labels()[0]
    a.legend(lines, [ln.get_label() for ln in lines], fontsize=7, loc="best")
    cmap = colormaps["viridis"]
    for j, hh in enumerate(hs):
        col = cmap(j / max(1, len(hs) - 1) * 0.85)
        s = (h == hh) & (rate == r_max)
        o = np.argsort(ut[s])
        x = ut[s][o] * (1 + 0.03 * (j - (len(hs) - 1) / 2))  # a small offset so the bars do not overlap
        b.vlines(x, r["h_stop_over_d"][s][o], h[s][o], color=col, lw=3, alpha=0.7)
        b.plot(x, h[s][o], "o", color=col, label=rf"$h_{{start}}$ = {hh:g} d")
        b.plot(x, r["h_stop_over_d"][s][o], "o", color=col, mfc="white")
        dd.plot(ut[s][o], r["delta_h_over_d"][s][o], "o-", color=col, label=rf"$h_{{start}}$ = {hh:g} d")
    b.set_xlabel(r"$u_t$ [m/s]")
    b.set_ylabel(r"$h_{start}$ (filled), $h_{stop}$ (open) / d")
    b.set_title(rf"b) {r_max:g} deg/s; bars: erosion $\Delta h$", fontsize=10)
    b.legend(fontsize=7)
    c.set_xlabel(r"$h_{start}$ / d")
    c.set_ylabel(r"$\Delta h = h_{start} - h_{stop}$ [d]")
    c.set_title(f"c) $u_t$ = {u_max:g} m/s", fontsize=10)
    c.legend(fontsize=7)
    dd.set_xlabel(r"$u_t$ [m/s]")
    dd.set_ylabel(r"$\Delta h$ [d]")
    dd.set_title(f"d) {r_max:g} deg/s", fontsize=10)
    dd.legend(fontsize=7)
    for x in (a, b, c, dd):
        x.grid(alpha=0.3)
    missing = int((~ok).sum())
    geo = f"L = {float(r['length_m'][0]):g} m, camera at {float(r['camera_m'][0]):g} m"
    law = "Pouliquen-Forterre" if str(r.get("friction", ["local"])[0]) == "pouliquen" else "mu(I)"
    fig.suptitle(f"Open chute, depth-averaged {law} ({geo}, u_stop = {float(r['u_stop_m_s'][0]):g} m/s)"
                 + (f"; {missing} of {len(ok)} runs not detected or not stopped (left out)" if missing else ""),
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def erosion_history_figure(hist: dict, row: dict, path: str) -> None:
    """Spatio-temporal plot of one run (paper Fig. 5c): the surface velocity u_s(x, t) (log
    colour, x along the chute, t downwards on a log axis), the camera window (white lines), the detection time t_start
    (dashed) and the end t_stop; right: the camera's u_s(t) against u_t and u_stop, and h(x) at
    detection and at the end. ``hist``: one run of ``erosion_history`` (``x_m`` added); ``row``:
    its erosion.csv row."""
    t, x = np.asarray(hist["t_s"]), np.asarray(hist["x_m"])
    u = np.asarray(hist["u_s_m_s"])
    fig = Figure(figsize=(13, 4.6))
    a, b, c = fig.subplots(1, 3, gridspec_kw=dict(width_ratios=[1.3, 1, 1]))
    pos = np.isfinite(t) & (t > 0)  # log time axis: the ramp (seconds) and the hold (minutes) both visible
    floor = 0.2 * float(row["u_stop_m_s"])
    im = a.pcolormesh(x, t[pos], np.maximum(u[pos], floor), shading="nearest", cmap="magma",
                      norm=LogNorm(vmin=floor, vmax=max(float(np.nanmax(u[pos])), 2 * floor)))
    fig.colorbar(im, ax=a, label=r"$u_s$ [m/s] (log)")
    a.set_yscale("log")
    a.invert_yaxis()
    xc, w = float(row["camera_m"]), float(row.get("window_m", 0.0))
    for xx in (xc - w / 2, xc + w / 2):
        a.axvline(xx, color="w", lw=0.8)
    ts = float(row["t_start_s"])
    if np.isfinite(ts):
        a.axhline(ts, color="c", ls="--", lw=1.2, label=r"$t_t$: $u_s$ = $u_t$ at the camera")
        a.legend(fontsize=7, loc="lower left")
    a.set_xlabel("x from the closed upper end [m]")
    a.set_ylabel("t [s] (log)")
    a.set_title(f"h_start = {float(row['h_start_over_d']):g} d, {float(row['rate_deg_s']):g} deg/s, "
                f"u_t = {float(row['u_t_m_s']):g} m/s", fontsize=9)
    b.plot(t[pos], np.asarray(hist["u_camera_m_s"])[pos], "k-")
    b.set_xscale("log")
    b.axhline(float(row["u_t_m_s"]), color="c", ls="--", lw=1, label="$u_t$")
    b.axhline(float(row["u_stop_m_s"]), color="m", ls=":", lw=1, label="$u_{stop}$")
    b.set_yscale("log")
    b.set_ylim(max(1e-4, 0.2 * float(row["u_stop_m_s"])), None)
    b.set_xlabel("t [s] (log)")
    b.set_ylabel(r"camera $u_s$ [m/s]")
    b2 = b.twinx()
    b2.plot(t[pos], np.asarray(hist["theta_deg"])[pos], color="0.5", lw=1)
    b2.set_ylabel(r"$\theta$ [deg] (grey)")
    b.legend(fontsize=7)
    h = np.asarray(hist["h_over_d"])
    good = np.flatnonzero(np.isfinite(t))
    i_det = int(np.nanargmin(np.abs(t - ts))) if np.isfinite(ts) else int(good[len(good) // 2])
    for i, lab in ((0, "filled"), (i_det, "at detection"), (int(good[-1]), "at the end")):
        c.plot(x, h[i], label=f"{lab}, t = {t[i]:.1f} s")
    c.axvspan(xc - w / 2, xc + w / 2, color="0.85")
    c.set_xlabel("x [m]")
    c.set_ylabel("h / d")
    c.legend(fontsize=7)
    for z in (a, b, c):
        z.grid(alpha=0.2)
    fig.tight_layout()
    _save(fig, path)


# ---------------------------------------------------------------- inertia against nonlocality (issue 13)

_DECOMPOSITION_STYLES = {"local_qs": ("local, quasi-static", ":"), "local": ("local + inertia", "-"),
                         "nonlocal_qs": ("nonlocal, quasi-static", "--"), "nonlocal": ("nonlocal + inertia", "-.")}


def inertia_vs_nonlocal_figure(panels: dict, path: str) -> None:
    """The issue-13 decomposition: theta_start, theta_stop and their difference against h/d for the
    four models of :func:`granular_jax.sweep.inertia_vs_nonlocal` (line style) and each rate
    (colour), one row per dataset in ``panels`` ({title: dataset}, e.g. the glass-bead A and A = 0)."""
    fig = Figure(figsize=(14, 4.2 * len(panels)))
    axes = fig.subplots(len(panels), 3, squeeze=False)
    for row, (title, ds) in zip(axes, panels.items()):
        h = ds["h_over_d"].values
        for i, rate in enumerate(ds["rate_deg_s"].values):
            c = _colour(rate, i)
            for m, (label, ls) in _DECOMPOSITION_STYLES.items():
                if m.endswith("_qs") and i > 0:
                    continue  # quasi-static curves do not depend on the rate: drawn once, in black
                c_qs = "k" if m.endswith("_qs") else c
                lab = label if m.endswith("_qs") else (f"{label}, {rate:g} deg/s")
                for ax, var in zip(row, ("theta_start", "theta_stop", "hysteresis")):
                    ax.plot(h, ds[f"{var}_{m}"].values[:, i], ls=ls, color=c_qs, lw=1.4,
                            label=lab if var == "theta_start" else None)
        for ax, name in zip(row, (r"$\theta_{start}$", r"$\theta_{stop}$", r"$\theta_{start}-\theta_{stop}$")):
            ax.set_xlabel("h / d")
            ax.set_ylabel(f"{name} [deg]")
            ax.grid(alpha=0.2)
        row[0].set_title(f"{title}: u_t = {ds.attrs['u_t_m_s']:g} m/s, u_stop = {ds.attrs['u_stop_m_s']:g} m/s, "
                         f"t0 = {ds.attrs['t0_s']:g} s", fontsize=9)
        row[1].set_title(r"quasi-static stop: arctan $\mu_s$ (local), h = $h_{stop}(\theta)$ (nonlocal)", fontsize=9)
        row[2].set_title("apparent hysteresis", fontsize=9)
        row[0].legend(fontsize=6.5, ncol=2)
    fig.tight_layout()
    _save(fig, path)
