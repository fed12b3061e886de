"""Measurements: surface velocity, energies and depth profiles (internal units unless noted).

Solid fraction (SPEC section 3): the monolayer's phi is the 3D-equivalent volume fraction,
phi = (grain mass per unit x-z area) / (rho d), d the mean diameter (the slab thickness).
For spheres of one size that is 2/3 of the disc area fraction. Stresses are per unit volume
of the same slab (x-z area times d), so a static layer has sigma_zz = int rho phi g cos(theta) dz
and compares directly with the continuum's rho phi g cos(theta) (h - z).

Sign conventions: sigma_zz > 0 in compression; sigma_xz > 0 when the material above drags
the material below downslope (+x), as in the continuum's sigma_xz = mu sigma_zz.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .contact import contact_forces
from .system import Chute, Law, wrap_x

Z_BASE = 1.5  # d: the base surface (mean top of the base grains, see prepare.py)
PHI_MIN = 0.3  # a profile bin is dense (bulk, not the dilute top) if its phi is at least this
U_FLOW = 5e-3  # m/s: a run flows if its late mean u_top exceeds this (7x the DEM stop threshold)
STEADY_TOL = 0.05  # a run is steady if the means of the two halves of its window differ by less
MOMENTUM_TOL = 0.005  # ... and by the momentum balance if its bulk |mu - tan theta| is below this
SURFACE_BIN = 1.0  # d: width of the x bins for the local top
SURFACE_DEPTH = 1.0  # d: a grain is at the surface if its top is within this of the local top


def surface_mask(pos, chute: Chute, bin_width=SURFACE_BIN, depth=SURFACE_DEPTH):
    """Surface grains and their x bins: the x axis is cut in bins of ~bin_width; the local top
    is max(z_i + R_i) over the mobile grains whose centre lies in the bin; a grain is at the
    surface if z_i + R_i >= local top - depth."""
    nb = max(1, int(round(chute.lx / bin_width)))
    mob = chute.inv_mass > 0
    b = jnp.clip((pos[:, 0] / chute.lx * nb).astype(jnp.int32), 0, nb - 1)
    top = pos[:, 1] + chute.radius
    top_b = jax.ops.segment_max(jnp.where(mob, top, -jnp.inf), b, nb)
    surf = mob & (top >= top_b[b] - depth)
    return surf, b, nb


def u_top(pos, vel, chute: Chute):
    """Mean downslope velocity of the surface grains, averaged over x bins (each occupied bin
    weighs the same) [sqrt(g d)]."""
    surf, b, nb = surface_mask(pos, chute)
    num = jax.ops.segment_sum(jnp.where(surf, vel[:, 0], 0.0), b, nb)
    cnt = jax.ops.segment_sum(surf.astype(vel.dtype), b, nb)
    occ = cnt > 0
    ub = num / jnp.where(occ, cnt, 1.0)
    return jnp.sum(jnp.where(occ, ub, 0.0)) / jnp.maximum(jnp.sum(occ), 1).astype(ub.dtype)


def kinetic_energy(vel, omega, chute: Chute):
    """Translational + rotational kinetic energy of the mobile grains [rho d^4 g]."""
    mob = chute.inv_mass > 0
    m = jnp.where(mob, jnp.pi / 6 * (2 * chute.radius) ** 3, 0.0)
    return 0.5 * jnp.sum(m[:, None] * vel**2) + 0.5 * jnp.sum(m * (2 * chute.radius) ** 2 / 10 * omega**2)


def observe(state, chute: Chute):
    """Per-block observables recorded by the driver (internal units)."""
    mob = chute.inv_mass > 0
    return dict(
        step=state.step,
        u_top=u_top(state.pos, state.vel, chute),
        ke=kinetic_energy(state.vel, state.omega, chute),
        n_sliding=state.n_sliding,
        z_max=jnp.max(jnp.where(mob, state.pos[:, 1], -jnp.inf)),
    )


def disc_fraction_below(zc, r, z):
    """Fraction of the disc (centre height zc, radius r) lying below height z."""
    y = jnp.clip((z - zc) / r, -1.0, 1.0)
    return (y * jnp.sqrt(1 - y * y) + jnp.arcsin(y) + jnp.pi / 2) / jnp.pi


def _segment_fraction(z0, z1, e0, e1):
    """Fraction of the segment [z0, z1] (any order) inside the bins [e0, e1) (broadcast)."""
    lo, hi = jnp.minimum(z0, z1), jnp.maximum(z0, z1)
    length = hi - lo
    inside = jnp.clip(jnp.minimum(hi, e1) - jnp.maximum(lo, e0), 0.0, None)
    point = ((lo >= e0) & (lo < e1)).astype(z0.dtype)
    return jnp.where(length > 1e-12, inside / jnp.where(length > 1e-12, length, 1.0), point)


class ProfileSums(eqx.Module):
    """Sums over one snapshot for every z bin (to be added over snapshots, then reduced by
    :func:`profiles`). mass [rho d^3]; mom_x, mom_z; kin: Sum m v_a v_b (xx, xz, zz);
    contact: Sum F_a dr_b w (xx, xz, zx, zz) in the tension convention; n: snapshots."""

    mass: jnp.ndarray
    mom: jnp.ndarray
    kin: jnp.ndarray
    contact: jnp.ndarray
    omega: jnp.ndarray
    n: jnp.ndarray


def profile_sums(state, chute: Chute, law: Law, edges) -> ProfileSums:
    """Coarse-graining of one snapshot onto z bins with ``edges`` (nb+1,) [d].

    Mass: each disc is split between bins by its exact area fraction. Contact stress (method
    of planes / Irving-Kirkwood in 1D): each contact adds F (x) dr times the fraction of its
    branch vector lying in the bin.
    """
    n = chute.n
    e0, e1 = edges[:-1], edges[1:]
    mob = chute.inv_mass > 0
    m = jnp.where(mob, jnp.pi / 6 * (2 * chute.radius) ** 3, 0.0)
    z, r = state.pos[:, 1:2], chute.radius[:, None]
    frac = disc_fraction_below(z, r, e1[None]) - disc_fraction_below(z, r, e0[None])  # (N, nb)
    w = m[:, None] * frac
    vx, vz = state.vel[:, 0:1], state.vel[:, 1:2]
    mass = jnp.sum(w, 0)
    mom = jnp.stack([jnp.sum(w * vx, 0), jnp.sum(w * vz, 0)], -1)
    kin = jnp.stack([jnp.sum(w * vx * vx, 0), jnp.sum(w * vx * vz, 0), jnp.sum(w * vz * vz, 0)], -1)
    omg = jnp.sum(w * state.omega[:, None], 0)
    law0 = eqx.tree_at(lambda l: l.dt, law, jnp.zeros_like(jnp.asarray(law.dt)))
    c = state.contacts
    idx = c.nbrs.idx
    pos, vel, om = state.pos, state.vel, state.omega
    dx = wrap_x(pos[idx, 0] - pos[:, 0:1], chute.lx)
    dz = pos[idx, 1] - pos[:, 1:2]
    w_sum = (chute.radius * om)[:, None] + c.r_j * om[idx]
    fx, fz, *_ = contact_forces(dx, dz, vel[idx, 0] - vel[:, 0:1], vel[idx, 1] - vel[:, 1:2], w_sum, c.r_sum,
                                c.m_eff, c.shear, idx < n, law0)
    seg = _segment_fraction(pos[:, 1][:, None, None], (pos[:, 1][:, None] + dz)[..., None], e0, e1)  # N,K,nb
    half = 0.5  # full table: each pair twice
    cxx = half * jnp.einsum("ik,ikb->b", fx * dx, seg)
    cxz = half * jnp.einsum("ik,ikb->b", fx * dz, seg)
    czx = half * jnp.einsum("ik,ikb->b", fz * dx, seg)
    czz = half * jnp.einsum("ik,ikb->b", fz * dz, seg)
    bi, bk = c.bi, c.bk
    bv = bi < n
    dxb = wrap_x(pos[bk, 0] - pos[bi, 0], chute.lx)
    dzb = pos[bk, 1] - pos[bi, 1]
    mb = 1.0 / jnp.where(bv, chute.inv_mass[bi], 1.0)
    bx, bz, *_ = contact_forces(dxb, dzb, -vel[bi, 0], -vel[bi, 1], chute.radius[bi] * om[bi],
                                chute.radius[bi] + chute.radius[bk], mb, c.bshear, bv, law0)
    segb = _segment_fraction(pos[bi, 1][:, None], (pos[bi, 1] + dzb)[:, None], e0, e1)
    cxx = cxx + jnp.einsum("p,pb->b", bx * dxb, segb)
    cxz = cxz + jnp.einsum("p,pb->b", bx * dzb, segb)
    czx = czx + jnp.einsum("p,pb->b", bz * dxb, segb)
    czz = czz + jnp.einsum("p,pb->b", bz * dzb, segb)
    contact = jnp.stack([cxx, cxz, czx, czz], -1)
    return ProfileSums(mass, mom, kin, contact, omg, jnp.ones((), mass.dtype))


profile_sums_jit = jax.jit(profile_sums)


profile_sums_batch_jit = jax.jit(jax.vmap(profile_sums, in_axes=(0, 0, 0, None)))
"""Per-member :func:`profile_sums` of a batch (leaves with a leading batch axis); summed over
members (:func:`ensemble_sums`) they give the ensemble average."""


def mean_velocity(s: ProfileSums):
    """The mass-weighted mean downslope velocity of the layer in a snapshot's profile sums
    (internal units; per member, (B,), for a batch's sums)."""
    return np.sum(np.asarray(s.mom)[..., 0], -1) / np.sum(np.asarray(s.mass), -1)


def accel_over_g_cos(t, u, theta):
    """The layer's momentum balance dU/dt / (g cos theta) = tan theta - mu_base: the
    least-squares slope of the mean velocities ``u`` ((n,) or (n, B)) against the times ``t``
    ((n,), internal units, g = 1); theta [rad]. Returns () or (B,)."""
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    slope = np.polyfit(t - t.mean(), u.reshape(len(t), -1), 1)[0] / np.cos(theta)
    return slope if u.ndim > 1 else slope[0]


def ensemble_sums(s: ProfileSums) -> ProfileSums:
    """Sums of a batch's members added up (an ensemble average once :func:`profiles` divides
    by the snapshot count ``n``)."""
    return jax.tree_util.tree_map(lambda a: np.sum(np.asarray(a), axis=0), s)


def add_sums(a: ProfileSums | None, b: ProfileSums) -> ProfileSums:
    return b if a is None else jax.tree_util.tree_map(jnp.add, a, b)


def profiles(s: ProfileSums, edges, lx: float, theta: float, d_mean: float = 1.0) -> dict:
    """Depth profiles from summed snapshots (internal units: stress in rho g d, rates in
    sqrt(g/d)). Volume of a bin: lx * dz * d_mean (the slab).

    Returns numpy arrays: z (bin centres), phi, u, w (normal velocity), omega, sigma_xz, sigma_zz,
    their kinetic and contact parts, shear_rate du/dz (centred differences), I = |du/dz| d
    sqrt(rho/sigma_zz), mu = sigma_xz / sigma_zz, and the weight of the layer above each bin
    centre, int_z^inf phi cos(theta) dz' (the static sigma_zz).
    """
    e = np.asarray(edges, float)
    dzb = np.diff(e)
    zc = 0.5 * (e[1:] + e[:-1])
    n = float(s.n)
    vol = lx * dzb * d_mean * n
    mass = np.asarray(s.mass)
    with np.errstate(invalid="ignore", divide="ignore"):
        phi = mass / vol
        u = np.asarray(s.mom[:, 0]) / mass
        wv = np.asarray(s.mom[:, 1]) / mass
        om = np.asarray(s.omega) / mass
        kin = np.asarray(s.kin)
        # fluctuations about the time-and-x averaged velocity of the bin
        kxz = (kin[:, 1] - mass * u * wv) / vol
        kzz = (kin[:, 2] - mass * wv * wv) / vol
        c = np.asarray(s.contact) / vol[:, None]
        # tension-convention T = -(kinetic) + contact (1/V) Sum F_on_i (x) (r_j - r_i)
        txz = -kxz + c[:, 1]
        tzz = -kzz + c[:, 3]
        sigma_zz = -tzz
        sigma_xz = txz
        shear = np.gradient(u, zc)
        inertial = np.abs(shear) * d_mean / np.sqrt(np.maximum(sigma_zz, 1e-300))
        mu = sigma_xz / sigma_zz
    phi0 = np.nan_to_num(phi)
    # weight above the bin centre: integral of phi cos(theta) dz from zc to the top
    cum = np.concatenate([np.cumsum((phi0 * dzb)[::-1])[::-1], [0.0]])
    weight = (cum[1:] + 0.5 * phi0 * dzb) * np.cos(theta)
    return dict(z=zc, phi=phi, u=u, w=wv, omega=om, sigma_xz=sigma_xz, sigma_zz=sigma_zz,
                sigma_xz_kinetic=-kxz, sigma_zz_kinetic=kzz, sigma_xz_contact=c[:, 1],
                sigma_zz_contact=-c[:, 3], shear_rate=shear, I=inertial, mu=mu, weight_above=weight)


# ------------------------------------------------------------------ a profile's bulk and surface


def bulk_phi(phi, phi_min=PHI_MIN) -> float:
    """Bulk solid fraction of a profile: the median phi over the bins with phi >= phi_min
    (NaN if there are none). The one definition behind :func:`surface_height`,
    :func:`bulk` and :func:`bagnold_fit`."""
    phi = np.nan_to_num(np.asarray(phi, float))
    dense = phi >= phi_min
    return float(np.median(phi[dense])) if dense.any() else float("nan")


def surface_height(z, phi, phi_min=PHI_MIN, z_base=Z_BASE) -> float:
    """Free-surface height of a profile [d]: the highest bin centre where phi is at least
    half the :func:`bulk_phi` (``z_base`` if no bin is dense)."""
    z, phi = np.asarray(z, float), np.nan_to_num(np.asarray(phi, float))
    phi_b = bulk_phi(phi, phi_min)
    filled = np.flatnonzero(phi >= 0.5 * phi_b) if np.isfinite(phi_b) else np.array([], int)
    return float(z[filled.max()]) if filled.size else float(z_base)


def bulk(pr: dict, margin=2.0, phi_min=PHI_MIN, z_base=Z_BASE) -> dict:
    """The bulk bins of a profile (:func:`profiles`): dense (phi >= phi_min), at least
    ``margin`` [d] above the base surface ``z_base`` and below the free surface
    (:func:`surface_height`), with finite I and mu and sigma_zz > 0. Returns mask,
    z_surface [d], the bulk means phi, I, mu and n_bins."""
    z, phi = np.asarray(pr["z"]), np.nan_to_num(np.asarray(pr["phi"], float))
    z_surf = surface_height(z, phi, phi_min, z_base)
    mask = (phi >= phi_min) & (z >= z_base + margin) & (z <= z_surf - margin)
    mask &= np.isfinite(pr["I"]) & np.isfinite(pr["mu"]) & (np.asarray(pr["sigma_zz"]) > 0)
    mean = lambda k: float(np.mean(np.asarray(pr[k])[mask])) if mask.any() else np.nan  # noqa: E731
    return dict(mask=mask, z_surface=z_surf, phi=mean("phi"), I=mean("I"), mu=mean("mu"), n_bins=int(mask.sum()))


def bagnold_fit(z, u, phi, z_base=Z_BASE, lo=0.2, hi=0.8, p_range=(0.3, 4.0)) -> dict:
    """Fit the steady profile to u(z) = u_s - A x(z)^p over the bulk; Bagnold: p = 3/2.

    z, u, phi: (n_bins,) bin centres [d], velocity, solid fraction of a coarse-grained profile
    (uniform bins). x is the overburden depth, the mass above z in units of the bulk phi,
    x(z_k) = dz (phi_k / 2 + sum_{j>k} phi_j) / phi_bulk (:func:`bulk_phi`), so that p is the
    exponent of u against the pressure P = rho phi_bulk g cos(theta) x that mu(I) relates it
    to (gamma_dot ~ sqrt(P) at constant I); p, u_s and the fitted bins do not depend on the
    scale phi_bulk. Unlike h - z it needs no surface height, and u_s is fitted rather than
    read at a surface, so the dilute, fast top layer does not bend the fit. Bulk: lo H < x <
    hi H with H = x(z_base), the depth of the layer above the base. Least squares in u:
    linear in (u_s, A) for each p, p by a grid search refined by golden section over
    ``p_range``. Returns dict(p, A, u_s, r2, H, n, x, fitted): r2 of u over the n fitted
    bins, x (n_bins,) the depth of every bin, fitted (n_bins,) the bins used.
    """
    z, u, phi = (np.asarray(v, float) for v in (z, u, phi))
    phi0 = np.nan_to_num(phi)
    dz = float(np.median(np.diff(z)))
    above = np.concatenate([np.cumsum(phi0[::-1])[::-1][1:], [0.0]])
    x = dz * (0.5 * phi0 + above) / bulk_phi(phi0)
    H = float(np.interp(z_base, z, x))
    sel = (x > lo * H) & (x < hi * H) & np.isfinite(u)
    xs, us = x[sel], u[sel]
    if xs.size < 4:
        raise ValueError(f"bagnold_fit: only {xs.size} bulk bins (need 4)")

    def solve(p):
        m = np.stack([np.ones_like(xs), -xs**p], 1)
        coef, *_ = np.linalg.lstsq(m, us, rcond=None)
        return coef, float(np.sum((m @ coef - us) ** 2))

    grid = np.linspace(*p_range, 75)
    k = int(np.argmin([solve(p)[1] for p in grid]))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(60):
        c, d = b - g * (b - a), a + g * (b - a)
        if solve(c)[1] < solve(d)[1]:
            b = d
        else:
            a = c
    p = 0.5 * (a + b)
    (u_s, amp), sse = solve(p)
    r2 = 1.0 - sse / float(np.sum((us - us.mean()) ** 2))
    return dict(p=float(p), A=float(amp), u_s=float(u_s), r2=float(r2), H=H, n=int(xs.size), x=x, fitted=sel)


# ------------------------------------------------------------------ steady flow


def steady_stats(u, steady_tol=STEADY_TOL, u_flow=U_FLOW) -> dict:
    """Steady-flow statistics of the u_top samples of a measurement window [m/s], (n,) or
    (n, B) for a batch (statistics per member):

    - u_top_m_s, u_top_std_m_s: mean and spread (standard deviation) over the window;
    - u_late_m_s: the mean over its last quarter; ``flowing``: u_late_m_s > u_flow;
    - drift: |mean of the second half - mean of the first half| / |window mean|;
    - steady: flowing and drift < steady_tol (a run still accelerating or decelerating
      fails it; it is kept and flagged, never dropped).
    """
    u = np.asarray(u, float)
    half, q = len(u) // 2, max(1, len(u) // 4)
    mean = u.mean(axis=0)
    drift = np.abs(u[half:].mean(axis=0) - u[:half].mean(axis=0)) / np.maximum(np.abs(mean), 1e-12)
    late = u[-q:].mean(axis=0)
    flowing = late > u_flow
    return dict(u_top_m_s=mean, u_top_std_m_s=u.std(axis=0), u_late_m_s=late, drift=drift, flowing=flowing,
                steady=flowing & (drift < steady_tol))
