"""Building a packing: rough base, random pour, flow at 24 deg (until steady), settle at 8 deg.

Layer thickness h (a definition, used everywhere in the package): the thickness that the
layer's mass would have at the continuum's solid fraction, h = M / (rho phi_ref d L_x) with
phi_ref = Material.phi = 0.52 (3D-equivalent phi, SPEC section 3). The grain count is fixed
by h alone, N = round(phi_ref L_x h / E[m]) (E[m] of the size distribution), so packings of
different seeds have the same N and can be batched. Heights z are measured from the bottom
of the base grains; the base surface (mean top of the base grains) is at about 1.5 d.

Sizes: truncated Gaussian (paper Appendix A: mean 1 d, standard deviation 1 d, truncated to
+-20 %; with such a wide Gaussian the truncated distribution is close to uniform on
[0.8, 1.2] d). The base alternates 0.5 d and 2.5 d (each +-20 %), evenly spaced (pitch L_x /
n_base, n_base even, about 1.5 d), centres at their radius above z = 0.
"""

from __future__ import annotations

import math
import os

import jax.numpy as jnp
import numpy as np

from .._checks import check_positive
from ..params import Material
from ..protocol import START_THETA0_DEG, STOP_THETA0_DEG, Protocol
from .neighbors import dense_capacities
from .measure import STEADY_TOL, U_FLOW
from .driver import advance, restart
from .series import series_si
from .sim import Sim, new_sim
from .steady import flow_until_steady
from .settings import Settings
from .system import Chute, Law, Units

H_MIN = 4.0  # d: thinner layers are not a chute flow
LX_MIN = 6.0  # d: the neighbour cell list needs 3 cells of ~1.5 d and the base a few pitches


def truncated_gaussian(rng: np.random.Generator, n: int, mean=1.0, sigma=1.0, half_width=0.2):
    """n samples of N(mean, (sigma*mean)^2) truncated to mean (1 +- half_width) (rejection)."""
    out = np.empty(0)
    while out.size < n:
        x = rng.normal(mean, sigma * mean, size=4 * n + 16)
        out = np.concatenate([out, x[np.abs(x - mean) <= half_width * mean]])
    return out[:n]


def mean_mass(sigma=1.0, half_width=0.2) -> float:
    """E[(pi/6) d^3] of the truncated Gaussian (mean 1) by quadrature [rho d^3]."""
    x = np.linspace(1 - half_width, 1 + half_width, 20001)
    w = np.exp(-0.5 * ((x - 1) / sigma) ** 2)
    return float(np.trapezoid(np.pi / 6 * x**3 * w, x) / np.trapezoid(w, x))


def grain_count(h: float, lx: float, phi_ref: float = 0.52, polydispersity: float = 0.2) -> int:
    return int(round(phi_ref * lx * h / mean_mass(half_width=polydispersity)))


# Memory per grain of a run (bytes, float64): the state and contact tables (~10 full-table
# slots and 4 half-table slots of int32 + 4 float64 each, with jax-md's cell list and the
# build's temporaries, about 1 kB) and XLA's copies of them inside a compiled chunk (x 2).
BYTES_PER_GRAIN = 2048
MEMORY_ENV = "GRANULAR_JAX_MEMORY_GB"  # the memory limit of check_geometry [GB] (default: this machine's)


def memory_limit() -> float:
    """The memory a DEM may plan for [bytes]: ``$GRANULAR_JAX_MEMORY_GB`` GB, else this
    machine's physical memory (24 GB where it cannot be read)."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return float(env) * 1e9
        except ValueError:
            raise ValueError(f"{MEMORY_ENV} must be a number of GB, got {env!r}") from None
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 24e9


def check_geometry(h, lx, members: int = 1, what: str = ""):
    """Raise a one-line ValueError unless a layer of thickness ``h`` [d] on a period ``lx``
    [d] is a chute flow (h >= :data:`H_MIN`, lx >= :data:`LX_MIN`) and ``members`` such
    systems run together (a campaign's batch: packings x rates) fit in memory: the grains
    (:func:`grain_count`) times :data:`BYTES_PER_GRAIN` against :func:`memory_limit`,
    estimated from the numbers alone, before anything is allocated."""
    check_positive("h", h, "d")
    check_positive("lx", lx, "d")
    if float(h) < H_MIN:
        raise ValueError(f"h must be >= {H_MIN:g} d (a few grains), got {float(h):g}")
    if float(lx) < LX_MIN:
        raise ValueError(f"lx must be >= {LX_MIN:g} d, got {float(lx):g}")
    n = grain_count(float(h), float(lx)) + 2 * max(2, int(round(float(lx) / 3.0)))
    need, limit = float(n) * int(members) * BYTES_PER_GRAIN, memory_limit()
    if need > limit:
        many = f" x {int(members)} {what or 'systems'}" if int(members) > 1 else ""
        raise ValueError(f"h = {float(h):g} d, lx = {float(lx):g} d: {n:.3g} grains{many} need about "
                         f"{need / 1e9:.3g} GB, more than the {limit / 1e9:.3g} GB of memory here "
                         f"(about {BYTES_PER_GRAIN / 1024:g} kB per grain; {MEMORY_ENV} sets the limit)")


def make_base(lx: float, rng, polydispersity=0.2):
    """(diameters, x, z) of the rough base."""
    nb = 2 * max(2, int(round(lx / 3.0)))
    big = np.arange(nb) % 2 == 1
    d = np.where(big, 2.5 * truncated_gaussian(rng, nb, half_width=polydispersity),
                 0.5 * truncated_gaussian(rng, nb, half_width=polydispersity))
    x = (np.arange(nb) + 0.5) * lx / nb
    return d, x, d / 2


def pour_positions(n: int, lx: float, diam, rng, z0=3.5, spacing=1.3):
    """Random deposition start: a loose jittered lattice above the base, random order."""
    per_row = max(1, int(lx // spacing))
    rows = int(math.ceil(n / per_row))
    sites = np.array([((c + 0.5) * lx / per_row, z0 + r * spacing) for r in range(rows) for c in range(per_row)])
    pick = np.sort(rng.choice(len(sites), size=n, replace=False))
    p = sites[pick]
    jit = 0.5 * (spacing - 1.2) * 0.9
    p = p + rng.uniform(-jit, jit, size=p.shape) * np.array([lx / per_row / spacing, 1.0])
    p[:, 0] = np.mod(p[:, 0], lx)
    return p


def build_chute(h: float, lx: float, seed: int, polydispersity=0.2, phi_ref=0.52, dtype=jnp.float64,
                lz_margin=12.0):
    """(chute, positions) before pouring: base + grains on a loose lattice (internal units)."""
    check_geometry(h, lx)
    rng = np.random.default_rng(seed)
    db, xb, zb = make_base(lx, rng, polydispersity)
    n = grain_count(h, lx, phi_ref, polydispersity)
    dm = truncated_gaussian(rng, n, half_width=polydispersity)
    pm = pour_positions(n, lx, dm, rng)
    lz = float(np.ceil(pm[:, 1].max() + lz_margin))
    chute = Chute.build(np.concatenate([db, dm]), len(db), lx, lz, dtype)
    pos = np.concatenate([np.stack([xb, zb], 1), pm])
    return chute, jnp.asarray(pos, dtype)


def _run_stage(sim: Sim, theta_deg: float, duration_s: float, until=None, on_chunk=None):
    """A stage at a fixed angle from t = 0 (:func:`~granular_jax.dem.driver.restart`): (sim,
    its series in SI)."""
    sim = advance(restart(sim, Protocol.constant(theta_deg)), duration_s=duration_s, stop_when=until,
                  on_chunk=on_chunk)
    return sim, series_si(sim)


def at_rest(u_max_m_s):
    """stop_when: the mean surface velocity of the last chunk and the rms velocity are below
    u_max (a batch: every member's)."""
    def f(sim):
        s = series_si(sim, last_s=0.0)  # the last chunk
        n = sim.blocks_per_chunk
        ke = np.max(s["ke_j"][-n:], axis=0)
        mass = np.asarray(sim.chute.mass)
        m_tot = np.sum(np.where(np.asarray(sim.chute.inv_mass) > 0, mass, 0.0), axis=-1) * sim.units.mass
        v_rms = np.sqrt(2 * ke / m_tot)
        return sim.chunk >= 2 and bool(np.all(v_rms < u_max_m_s)) and np.abs(s["u_top_m_s"][-n:]).max() < u_max_m_s
    return f


def pour(h: float, lx: float, seed: int, law: Law, units: Units, *, pour_s=Settings.pour_s, polydispersity=0.2,
         dtype=jnp.float64, on_chunk=None, log=print):
    """The first stage of :func:`prepare` only: the random pour at theta = 0, until the
    layer is nearly at rest (rms and surface velocity below 5 mm/s) or pour_s. Also a start
    for steady runs, which need no 8 deg settling. Returns (sim, info)."""
    chute, pos = build_chute(h, lx, seed, polydispersity, dtype=dtype)
    rng = np.random.default_rng(seed + 1)
    vel = jnp.asarray(np.where(np.arange(chute.n)[:, None] >= chute.n_base,
                               rng.normal(0, 0.1, size=(chute.n, 2)), 0.0), dtype)
    sim = new_sim(pos, vel, jnp.zeros(chute.n, dtype), chute, law.astype(dtype), Protocol.constant(0.0), units,
                  min_capacity=dense_capacities(chute, 0.3))
    info = {}
    sim, s = _run_stage(sim, 0.0, pour_s, until=at_rest(5e-3), on_chunk=on_chunk)
    info["pour_s"] = float(s["t_s"][-1])
    log(f"poured: t = {info['pour_s']:.3f} s, z_max = {s['z_max_m'][-1] / units.length:.1f} d")
    info.update(h=float(h), lx=float(lx), seed=int(seed), n_mobile=chute.n_mobile, n_base=chute.n_base)
    return sim, info


def prepare(h: float, lx: float, seed: int, law: Law, units: Units, *, pour_s=Settings.pour_s,
            flow_s=Settings.flow_s, settle_s=Settings.settle_s, flow_deg=STOP_THETA0_DEG, rest_deg=START_THETA0_DEG,
            rest_u=1e-4, polydispersity=0.2, dtype=jnp.float64, steady_window_s=None, steady_tol=STEADY_TOL,
            u_flow=U_FLOW, min_flow_s=0.0, on_chunk=None, log=print):
    """Pour (theta = 0, until at rest or pour_s), flow at ``flow_deg``, settle at
    ``rest_deg`` until the rms and surface velocities are below rest_u [m/s] (or settle_s).

    The flow stage: with ``steady_window_s`` (> 0; ``dem prepare`` and the campaigns pass
    :attr:`Settings.steady_window_s`) it flows until steady by the test of steady runs
    (:func:`granular_jax.dem.steady.flow_until_steady`, at least ``min_flow_s``), at most
    flow_s, and raises :class:`granular_jax.dem.errors.NotSteadyError` past that; without
    (None or 0) it flows for exactly flow_s. Every stage runs for its simulated time (not a
    chunk count). Returns (sim, info) with the settled state in ``sim`` (its history kept);
    info: flow_s (flowed), flow_u_top_m_s (mean u_top of the trailing steadiness window, or
    of the stage's second half), flow_drift (with the test)."""
    sim, info = pour(h, lx, seed, law, units, pour_s=pour_s, polydispersity=polydispersity, dtype=dtype,
                     on_chunk=on_chunk, log=log)
    if steady_window_s:
        sim, res = flow_until_steady(restart(sim, Protocol.constant(flow_deg)), flow_s, window_s=steady_window_s,
                                     steady_tol=steady_tol, u_flow=u_flow, min_s=min_flow_s, on_chunk=on_chunk,
                                     what="the flow stage of the packing")
        info["flow_s"] = sim.time_s
        info["flow_u_top_m_s"] = float(res["u_top_m_s"])
        info["flow_drift"] = float(res["drift"])
    else:
        sim, s = _run_stage(sim, flow_deg, flow_s, on_chunk=on_chunk)
        info["flow_s"] = float(s["t_s"][-1])
        info["flow_u_top_m_s"] = float(np.mean(s["u_top_m_s"][len(s["u_top_m_s"]) // 2:]))
    log(f"flowed at {flow_deg:g} deg: {info['flow_s']:.3f} s, u_top = {info['flow_u_top_m_s']:.3f} m/s"
        + (f" (steady: drift {info['flow_drift']:.3g})" if "flow_drift" in info else ""))
    sim, s = _run_stage(sim, rest_deg, settle_s, until=at_rest(rest_u), on_chunk=on_chunk)
    info["settle_s"] = float(s["t_s"][-1])
    info["settled_u_top_m_s"] = float(s["u_top_m_s"][-1])
    log(f"settled at {rest_deg:g} deg: {info['settle_s']:.3f} s, u_top = {info['settled_u_top_m_s']:.2e} m/s")
    info.update(flow_deg=float(flow_deg), rest_deg=float(rest_deg))
    return sim, info


def prepare_packings(h_over_d: float, st: Settings = Settings(), material: Material | None = None,
                     log=None) -> list[Sim]:
    """``st.packings`` settled packings of thickness h (seeds st.seed, st.seed + 1000, ...;
    :func:`prepare` with the settings' stages, law and dtype; the flow stage until steady
    over ``st.steady_window_s``, at most ``st.flow_s``). They share the grain count
    (it is fixed by h), so they batch (:func:`granular_jax.dem.batch.batch_sims`)."""
    material = material or Material()
    law, units = st.law(material), Units.of(material)
    log = log or (lambda m: None)
    return [prepare(h_over_d, st.lx, int(st.seed) + 1000 * k, law, units, pour_s=st.pour_s, flow_s=st.flow_s,
                    settle_s=st.settle_s, dtype=st.dtype, steady_window_s=st.steady_window_s,
                    steady_tol=st.steady_tol, u_flow=st.u_flow, min_flow_s=st.preflow_min_s, log=log)[0]
            for k in range(int(st.packings))]
