"""Batched threshold-angle solves: one compiled call, vectorised, sharded over devices.

A batch is a set of independent continuum solves (:func:`continuum.threshold_angle`). It is
split evenly over every visible device (``jax.devices()``: one CPU, several GPUs, or the
devices of all hosts after ``jax.distributed.initialize``) with ``jax.shard_map``, so each
device integrates its own members with no cross-device traffic; within a device the
members run either vectorised (``vmap``: every member waits for the slowest) or one after
the other (``lax.map``). The batch is fed in fixed-size chunks so a progress bar can
follow it; every chunk has the same shape, so the sweep compiles once.
"""

from __future__ import annotations

import itertools
import time
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from ._checks import check_choice, check_nonnegative, check_positive, check_range
from .continuum.ramps import SolverOptions, steady_start_angle, threshold_angle
from .params import Material, Rheology
from .protocol import FIELDS, START_THETA0_DEG, STOP_THETA0_DEG, Protocol
from .rheology import Nonlocal, critical_thickness, critical_thickness_deg_reading, theta_start_qs, theta_stop_qs

BATCH_FIELDS = ("h", "theta0", "theta_dot", "u_threshold", "is_stop", "mu_s", "beta")
NONLOCAL_FIELDS = ("A", "t0", "g_min")  # extra columns of a batch of NGF solves (:class:`Nonlocal`)


def protocol_columns(protocol: Protocol) -> dict:
    """A batched protocol's leaves as solve_batch columns (numpy, SI)."""
    return {k: np.asarray(getattr(protocol, k), dtype=float) for k in FIELDS if k in BATCH_FIELDS}


def _solve_local(cols, material: Material, options: SolverOptions, method: str):
    def one(c):
        row = dict(zip(BATCH_FIELDS + NONLOCAL_FIELDS, c))
        if "A" in row:
            rheology = Nonlocal(mu_s=row["mu_s"], beta=row["beta"], A=row["A"], t0=row["t0"], g_min=row["g_min"])
        else:
            rheology = Rheology(mu_s=row["mu_s"], beta=row["beta"])
        r = threshold_angle(row["h"], Protocol.of(row), rheology, material, options)
        return r.theta_deg, r.detected, r.t_s, r.num_steps, r.exhausted

    if method == "vmap":
        return jax.vmap(one)(cols)
    return jax.lax.map(one, cols)


@partial(jax.jit, static_argnames=("options", "method", "mesh"))
def _solve_sharded(cols, material, options, method, mesh):
    spec = PartitionSpec("batch")
    f = jax.shard_map(
        lambda c, m: _solve_local(c, m, options, method),
        mesh=mesh,
        in_specs=(spec, PartitionSpec()),
        out_specs=spec,
        check_vma=False,
    )
    return f(cols, material)


@jax.jit
def _theta_start_qs_batch(h, u_t, mu_s, beta, material):
    return jax.vmap(lambda h_, u_, m_, b_: theta_start_qs(h_, u_, Rheology(m_, b_), material))(h, u_t, mu_s, beta)


def check_stop_threshold(u_stop, h_over_d, theta0_deg, mu_s, beta, material: Material = Material()):
    """Raise unless a stop ramp from ``theta0_deg`` starts above its threshold: u_stop below the
    steady surface velocity (eq 6) of the thinnest layer with the largest mu_s and beta at theta0
    (a threshold above the initial flow is "detected" at once, at theta0: no stopping angle)."""
    from .rheology import steady_surface_velocity

    theta0 = np.deg2rad(float(theta0_deg))
    mu = float(np.max(mu_s))
    if not np.tan(theta0) > mu:
        raise ValueError(f"stop_theta0 = {float(theta0_deg):g} deg must lie above arctan(mu_s) = "
                         f"{np.rad2deg(np.arctan(mu)):.3g} deg (a stop ramp starts from steady flow)")
    h = float(np.min(h_over_d)) * float(material.d)
    u0 = float(steady_surface_velocity(theta0, h, Rheology(mu, float(np.max(beta))), material))
    if not float(u_stop) < u0:
        raise ValueError(f"u_stop must be < {u0:.3g} m/s, the initial flow's surface velocity (eq 6 at "
                         f"{float(theta0_deg):g} deg, h = {float(np.min(h_over_d)):g} d), got {float(u_stop):g}")


def default_method() -> str:
    """``lax.map`` on CPUs (measured faster for mixed start/stop batches), ``vmap`` elsewhere."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def solve_batch(
    columns: dict,
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    method: str | None = None,
    chunk: int | None = None,
    progress: bool | None = None,
) -> dict:
    """Solve a flat batch of ramps.

    columns: dict of equal-length 1D arrays named ``BATCH_FIELDS`` (SI: h [m], angles
    [rad], theta_dot [rad/s], u_threshold [m/s], is_stop 0/1, mu_s, beta), plus
    ``NONLOCAL_FIELDS`` (A, t0 [s], g_min [1/s]) for a batch of NGF solves (:class:`Nonlocal`).
    Returns numpy arrays ``theta_deg``, ``detected``, ``t_s``, ``num_steps``, ``exhausted``
    of that length, identical on every process.
    """
    method = method or default_method()
    check_choice("method", method, ("vmap", "map"))
    n = len(np.asarray(columns["h"]))
    devices = np.array(jax.devices())
    mesh = Mesh(devices, ("batch",))
    ndev = devices.size
    nblocks = max(1, -(-n // (ndev * (chunk or 64))))
    per_device = -(-n // (nblocks * ndev))  # balanced blocks: little padding
    block = per_device * ndev
    padded = nblocks * block
    dtype = jnp.result_type(float)
    fields = BATCH_FIELDS + (NONLOCAL_FIELDS if "A" in columns else ())
    host = {k: np.asarray(columns[k], dtype=dtype) for k in fields}
    host = {k: np.concatenate([v, np.repeat(v[-1:], padded - n)]) for k, v in host.items()}
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    show = progress if progress is not None else nblocks > 1
    bar = None
    if show:
        bar = tqdm(total=n, desc="continuum solves", unit="solve", disable=jax.process_index() != 0)
    outs = []
    for b in range(nblocks):
        sl = slice(b * block, (b + 1) * block)
        cols = tuple(
            jax.make_array_from_callback((block,), sharding, lambda idx, v=host[k][sl]: v[idx]) for k in fields
        )
        res = _solve_sharded(cols, material, options, method, mesh)
        if jax.process_count() > 1:
            res = multihost_utils.process_allgather(res, tiled=True)
        outs.append(jax.tree.map(np.asarray, res))
        if bar is not None:
            bar.update(min(block, n - b * block))
    if bar is not None:
        bar.close()
    theta, detected, t_s, steps, exhausted = (np.concatenate([o[i] for o in outs])[:n] for i in range(5))
    if exhausted.any():
        warnings.warn(f"{int(exhausted.sum())} solve(s) ran out of steps (max_steps={options.max_steps}) before "
                      "their threshold: reported as not detected; raise SolverOptions.max_steps", stacklevel=2)
    return dict(theta_deg=theta, detected=detected.astype(bool), t_s=t_s, num_steps=steps,
                exhausted=exhausted.astype(bool))


def sweep(
    h_over_d,
    rate_deg_s,
    u_t=(0.1,),
    protocols=("start", "stop"),
    mu_s=None,
    beta=None,
    u_stop: float = 0.0,
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    method: str | None = None,
    progress: bool | None = None,
    start_theta0_deg: float = START_THETA0_DEG,
    stop_theta0_deg: float = STOP_THETA0_DEG,
    nonlocal_rheology: Nonlocal | None = None,
):
    """theta_start and theta_stop on a grid; returns an ``xarray.Dataset``.

    ``nonlocal_rheology``: solve with the NGF rheology (:class:`Nonlocal`), its A, t0 and g_min
    with each swept (mu_s, beta) (stop ramps need u_stop > 0); the dataset then also has
    ``theta_h_stop`` (h, mu_s): the angle at which h = h_stop(theta) (:func:`~granular_jax.rheology.h_stop`),
    the NGF quasi-static stopping angle.

    h_over_d: thicknesses h/d; rate_deg_s: ramp rates |theta_dot| [deg/s] (> 0); u_t:
    start thresholds [m/s] (> 0); mu_s, beta: rheologies to sweep (default the paper's);
    u_stop: stop threshold [m/s]; start ramps begin at rest at start_theta0_deg, stop ramps
    from steady flow at stop_theta0_deg (defaults: the paper's 8 and 24 deg). Variables:
    ``theta_start`` (h, rate, u_t, mu_s, beta), ``theta_stop`` (h, rate, mu_s, beta), their
    quasi-static counterparts (eq 7 and arctan mu_s), and ``h_c`` (rate) from eq 9 in both
    readings of the rate unit. Every solve in the grid goes through one compiled, sharded call
    (:func:`solve_batch`).
    """
    import xarray as xr  # slow to import; only the dataset builders need it

    material.validate()
    hs = np.atleast_1d(np.asarray(h_over_d, dtype=float))
    rates = np.atleast_1d(np.asarray(rate_deg_s, dtype=float))
    uts = np.atleast_1d(np.asarray(u_t, dtype=float))
    mus = np.atleast_1d(np.asarray(Rheology().mu_s if mu_s is None else mu_s, dtype=float))
    betas = np.atleast_1d(np.asarray(Rheology().beta if beta is None else beta, dtype=float))
    check_positive("h", hs, "grain diameters")
    check_positive("rate", rates, "deg/s (a magnitude: start ramps up, stop ramps down)")
    Rheology(mus, betas).validate()  # the documented ranges of mu_s and beta (params.RANGES)
    check_nonnegative("u_stop", u_stop, "m/s")
    check_range("start_theta0", start_theta0_deg, -90.0, 90.0, "deg")
    check_range("stop_theta0", stop_theta0_deg, -90.0, 90.0, "deg")
    protocols = tuple(protocols)
    for p in protocols:
        check_choice("protocol", p, ("start", "stop"))
    if "stop" in protocols:
        check_stop_threshold(u_stop, hs, stop_theta0_deg, mus, betas, material)
    if "start" in protocols:
        check_positive("u_t", uts, "m/s")
    if nonlocal_rheology is not None:
        nonlocal_rheology = nonlocal_rheology.validate()
        if "stop" in protocols and not u_stop > 0:
            check_positive("u_stop", u_stop, "m/s with the nonlocal rheology (arrest is asymptotic)")

    rows = []  # (protocol, ih, ir, iu, im, ib)
    for p in protocols:
        u_index = range(len(uts)) if p == "start" else [None]
        rows += [(p, *idx) for idx in itertools.product(range(len(hs)), range(len(rates)), u_index,
                                                         range(len(mus)), range(len(betas)))]
    kinds = np.array([r[0] for r in rows])
    prot = Protocol.from_columns(kinds, [rates[r[2]] for r in rows],
                                 [u_stop if r[3] is None else uts[r[3]] for r in rows],
                                 np.where(kinds == "stop", float(stop_theta0_deg), float(start_theta0_deg)))
    cols = dict(
        h=np.array([hs[r[1]] for r in rows]) * float(material.d),
        **protocol_columns(prot),
        mu_s=np.array([mus[r[4]] for r in rows]),
        beta=np.array([betas[r[5]] for r in rows]),
    )
    if nonlocal_rheology is not None:
        cols.update({k: np.full(len(rows), float(getattr(nonlocal_rheology, k))) for k in NONLOCAL_FIELDS})
    t0 = time.perf_counter()
    res = solve_batch(cols, material, options, method=method, progress=progress)
    elapsed = time.perf_counter() - t0

    coords = dict(h_over_d=hs, rate_deg_s=rates, u_t_m_s=uts, mu_s=mus, beta=betas)
    data = {}
    mask = np.array([r[0] == "start" for r in rows])
    if mask.any():
        shape = (len(hs), len(rates), len(uts), len(mus), len(betas))
        ths = res["theta_deg"][mask].reshape(shape)
        det = res["detected"][mask].reshape(shape)
        grid = [a.ravel() for a in np.meshgrid(hs * material.d, uts, mus, betas, indexing="ij")]
        qs = np.rad2deg(np.asarray(_theta_start_qs_batch(*grid, material))).reshape(
            len(hs), len(uts), len(mus), len(betas))
        dims = ("h_over_d", "rate_deg_s", "u_t_m_s", "mu_s", "beta")
        data["theta_start"] = (dims, ths, dict(units="deg", long_name="starting angle (continuum, transient)"))
        data["start_detected"] = (dims, det)
        data["theta_start_qs"] = (("h_over_d", "u_t_m_s", "mu_s", "beta"), qs,
                                  dict(units="deg", long_name="quasi-static starting angle, eq 7 (NaN: not "
                                                              "detected, u_t not reached below the give-up angle)"))
        data["start_qs_detected"] = (("h_over_d", "u_t_m_s", "mu_s", "beta"), np.isfinite(qs))
    mask = ~mask
    if mask.any():
        shape = (len(hs), len(rates), len(mus), len(betas))
        data["theta_stop"] = (("h_over_d", "rate_deg_s", "mu_s", "beta"), res["theta_deg"][mask].reshape(shape),
                              dict(units="deg", long_name="stopping angle (continuum, transient)"))
        data["stop_detected"] = (("h_over_d", "rate_deg_s", "mu_s", "beta"), res["detected"][mask].reshape(shape))
    data["theta_stop_qs"] = (("mu_s",), np.rad2deg(np.asarray(theta_stop_qs(Rheology(mu_s=mus)))),
                             dict(units="deg", long_name="quasi-static stopping angle arctan(mu_s)"))
    if nonlocal_rheology is not None:
        A = float(nonlocal_rheology.A)
        data["theta_h_stop"] = (("h_over_d", "mu_s"), np.rad2deg(np.arctan(
            mus[None, :] + (0.5 * np.pi * A / hs[:, None]) ** 2)), dict(
            units="deg", long_name="angle at which h = h_stop (NGF quasi-static stop, tan = mu_s + (pi A d / 2h)^2)"))
    rb = np.meshgrid(rates, mus, betas, indexing="ij")
    hc_rad = critical_thickness(np.deg2rad(rb[0]), Rheology(rb[1], rb[2]), material) / material.d
    hc_deg = critical_thickness_deg_reading(rb[0], Rheology(rb[1], rb[2]), material) / material.d
    data["h_c_over_d"] = (("rate_deg_s", "mu_s", "beta"), np.asarray(hc_rad),
                          dict(units="grain diameters", long_name="critical thickness eq 9, theta_dot in rad/s"))
    data["h_c_over_d_deg_reading"] = (("rate_deg_s", "mu_s", "beta"), np.asarray(hc_deg),
                                      dict(units="grain diameters",
                                           long_name="critical thickness eq 9, theta_dot entered in deg/s "
                                                     "(as the paper's Fig. 3 marks it)"))
    ds = xr.Dataset(data, coords=coords)
    ds["h_over_d"].attrs.update(units="grain diameters", long_name="layer thickness h/d")
    ds["rate_deg_s"].attrs.update(units="deg/s", long_name="inclination rate |theta_dot|")
    ds["u_t_m_s"].attrs.update(units="m/s", long_name="start detection threshold u_t")
    ds.attrs.update(
        u_stop_m_s=float(u_stop), rho_kg_m3=float(material.rho), d_m=float(material.d), phi=float(material.phi),
        g_m_s2=float(material.g), start_theta0_deg=float(start_theta0_deg), stop_theta0_deg=float(stop_theta0_deg),
        n_cells=options.n_cells, rtol=options.rtol, atol=options.atol,
        solves=len(rows), wall_s=elapsed, devices=len(jax.devices()),
    )
    if nonlocal_rheology is not None:
        ds.attrs.update(rheology="nonlocal", A=float(nonlocal_rheology.A), t0_s=float(nonlocal_rheology.t0),
                        g_min_1_s=float(nonlocal_rheology.g_min))
    return ds


def to_table(ds) -> list[dict]:
    """One row per solve: protocol, h_over_d, rate_deg_s, u_t_m_s, mu_s, beta, theta_deg,
    theta_qs_deg, detected (the layout of ``sweep.csv``); a nonlocal sweep adds rheology, A, t0_s,
    g_min_1_s and theta_h_stop_deg (the angle at which h = h_stop)."""
    ngf = ds.attrs.get("rheology") == "nonlocal"
    rows = []
    for p in ("start", "stop"):
        var = f"theta_{p}"
        if var not in ds:
            continue
        da = ds[var]
        for idx in itertools.product(*(range(ds.sizes[d]) for d in da.dims)):
            sel = dict(zip(da.dims, idx))
            c = {d: float(ds[d][i]) for d, i in sel.items()}
            if p == "start":
                qs = float(ds["theta_start_qs"].isel(h_over_d=sel["h_over_d"], u_t_m_s=sel["u_t_m_s"],
                                                     mu_s=sel["mu_s"], beta=sel["beta"]))
                ut = c["u_t_m_s"]
            else:
                qs = float(ds["theta_stop_qs"].isel(mu_s=sel["mu_s"]))
                ut = float(ds.attrs["u_stop_m_s"])
            theta = float(da.isel(sel))
            rows.append(dict(protocol=p, h_over_d=c["h_over_d"], rate_deg_s=c["rate_deg_s"], u_t_m_s=ut,
                             mu_s=c["mu_s"], beta=c["beta"], theta_deg=theta, theta_qs_deg=qs,
                             detected=bool(ds[f"{p}_detected"].isel(sel))))
            if ngf:
                rows[-1].update(rheology="nonlocal", A=ds.attrs["A"], t0_s=ds.attrs["t0_s"],
                                g_min_1_s=ds.attrs["g_min_1_s"], theta_h_stop_deg=float(
                                    ds["theta_h_stop"].isel(h_over_d=sel["h_over_d"], mu_s=sel["mu_s"])))
    return rows


def inertia_vs_nonlocal(h_over_d, rate_deg_s, u_t: float = 0.1, u_stop: float = 7e-4,
                        nonlocal_rheology: Nonlocal = Nonlocal(), material: Material = Material(),
                        options: SolverOptions = SolverOptions(), progress: bool | None = None):
    """theta_start and theta_stop [deg] of four models on one protocol (issue 13's decomposition):

    ``local_qs`` (eq 7 and arctan mu_s: neither inertia nor nonlocality), ``local`` (the transient
    mu(I) solves: inertia), ``nonlocal_qs`` (the steady NGF branch: u_top = u_t on it, and the angle
    where h = h_stop: nonlocality) and ``nonlocal`` (transient NGF solves: both). The same u_t for
    every start and the same u_stop > 0 for every transient stop (NGF needs one; the quasi-static
    stops are the arrest angles). Returns an ``xarray.Dataset`` with variables
    ``theta_{start,stop}_{model}`` on (h_over_d, rate_deg_s) (quasi-static ones repeated over rate)
    and ``hysteresis_{model}`` = start - stop.
    """
    import xarray as xr  # slow to import; only the dataset builders need it

    hs = np.atleast_1d(np.asarray(h_over_d, dtype=float))
    rates = np.atleast_1d(np.asarray(rate_deg_s, dtype=float))
    r = nonlocal_rheology.validate()
    local = Rheology(mu_s=r.mu_s, beta=r.beta)
    kw = dict(u_t=[u_t], mu_s=[r.mu_s], beta=[r.beta], u_stop=u_stop, material=material, options=options,
              progress=progress)
    loc = sweep(hs, rates, **kw)
    ngf = sweep(hs, rates, nonlocal_rheology=r, **kw)
    ones = np.ones((1, len(rates)))
    qs_start = np.rad2deg(np.asarray(theta_start_qs(hs * material.d, u_t, local, material)))[:, None] * ones
    qs_stop = np.full((len(hs), len(rates)), float(np.rad2deg(np.arctan(r.mu_s))))
    ssa = jax.jit(steady_start_angle, static_argnames="options")
    nl_start = np.array([float(ssa(h * material.d, u_t, r, material, options=options)) for h in hs])[:, None] * ones
    nl_stop = np.rad2deg(np.arctan(r.mu_s + (0.5 * np.pi * r.A / hs) ** 2))[:, None] * ones
    dims = ("h_over_d", "rate_deg_s")
    data = {
        "theta_start_local_qs": (dims, qs_start), "theta_stop_local_qs": (dims, qs_stop),
        "theta_start_local": (dims, loc["theta_start"].values[:, :, 0, 0, 0]),
        "theta_stop_local": (dims, loc["theta_stop"].values[:, :, 0, 0]),
        "theta_start_nonlocal_qs": (dims, nl_start), "theta_stop_nonlocal_qs": (dims, nl_stop),
        "theta_start_nonlocal": (dims, ngf["theta_start"].values[:, :, 0, 0, 0]),
        "theta_stop_nonlocal": (dims, ngf["theta_stop"].values[:, :, 0, 0]),
    }
    for m in ("local_qs", "local", "nonlocal_qs", "nonlocal"):
        data[f"hysteresis_{m}"] = (dims, data[f"theta_start_{m}"][1] - data[f"theta_stop_{m}"][1])
    ds = xr.Dataset(data, coords=dict(h_over_d=hs, rate_deg_s=rates))
    ds.attrs.update(u_t_m_s=float(u_t), u_stop_m_s=float(u_stop), mu_s=float(r.mu_s), beta=float(r.beta),
                    A=float(r.A), t0_s=float(r.t0), g_min_1_s=float(r.g_min), d_m=float(material.d))
    return ds
