"""The chute as arrays: grains (base + mobile), box, and the contact law in internal units.

Internal units (everything inside ``granular_jax.dem`` between the API and the files):
length d (mean grain diameter), time sqrt(d/g), mass rho d^3. So g = 1, a grain of
diameter d_i has mass (pi/6) d_i^3 and moment of inertia m_i d_i^2 / 10 (3D sphere,
paper Appendix A). Conversions to SI live in :class:`Units`.

Geometry: x downslope (periodic, period ``lx``), z normal to the base (free top). Grains
with index < ``n_base`` are the glued rough base (infinite mass: inverse mass 0).

Float32 needs a stiffness_scale. At the Table I stiffness the static overlap under the
weight of a 20 d layer is delta = 20 m g / k_n = 2.7e-7 d, while float32 resolves positions
near z = 20 d only to 20 eps = 2.4e-6 d: the overlaps (hence the contact forces) would be
rounding noise. With stiffness_scale = 100 the overlap is 2.7e-5 d (about 11 units of the
last place), with 1000 it is 2.7e-4 d. Use float64 at full stiffness, float32 with
stiffness_scale >= 100 (the CLI default).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_positive
from ..params import Contact, Material


class Units(eqx.Module):
    """SI values of the internal units (d, sqrt(d/g), rho d^3) for a :class:`Material`."""

    length: float  # m
    time: float  # s
    mass: float  # kg

    @classmethod
    def of(cls, material: Material) -> Units:
        d, g, rho = float(material.d), float(material.g), float(material.rho)
        return cls(length=d, time=math.sqrt(d / g), mass=rho * d**3)

    @property
    def velocity(self):
        return self.length / self.time

    @property
    def force(self):
        return self.mass * self.length / self.time**2

    @property
    def stress(self):
        """Stress unit rho g d [Pa] (force per length^2)."""
        return self.force / self.length**2


class Law(eqx.Module):
    """Contact law and time step in internal units (all traced leaves).

    k_n, k_t [rho d^2 g]; gamma_n, gamma_t [sqrt(g/d)] (force = gamma m_eff u);
    mu_p: Coulomb coefficient mu*; dt [sqrt(d/g)].
    """

    k_n: float
    k_t: float
    gamma_n: float
    gamma_t: float
    mu_p: float
    dt: float

    @classmethod
    def from_si(cls, contact: Contact, material: Material, dt_over_tcol: float = 0.1,
                stiffness_scale: float = 1.0) -> Law:
        """Table I contact (optionally softened by ``stiffness_scale``, see
        :meth:`granular_jax.Contact.scaled`) with dt = dt_over_tcol * t_col,
        t_col = d sqrt(rho/E), E = k_n/d of the (scaled) contact."""
        check_positive("stiffness_scale", stiffness_scale)
        check_dt_ratio(dt_over_tcol)
        c = contact.scaled(stiffness_scale) if float(stiffness_scale) != 1.0 else contact
        c.validate()
        u = Units.of(material)
        k_unit = u.force / u.length
        t_col = float(c.collision_time(material))
        return cls(k_n=float(c.k_n) / k_unit, k_t=float(c.k_t) / k_unit,
                   gamma_n=float(c.gamma_n) * u.time, gamma_t=float(c.gamma_t) * u.time,
                   mu_p=float(c.mu_p), dt=dt_over_tcol * t_col / u.time)

    def astype(self, dtype) -> Law:
        """The same law with every leaf as a ``dtype`` array (float32 or float64 runs)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)


FLOAT32_MIN_STIFFNESS = 100.0  # float32 runs need stiffness_scale >= this (the module docstring)


# Velocity Verlet is stable for omega_max dt < 2; for the stiffest pair (two of the smallest
# grains, m_eff = m_min/2) omega^2 = 2 k_n/m_min.  With d_min = 0.8 d that is dt/t_col < 0.83
# for Table I; we refuse above 0.5 (the paper uses 0.1) to keep a margin for damping.
DT_OVER_TCOL_MAX = 0.5


def check_dt_ratio(dt_over_tcol: float) -> None:
    if not (math.isfinite(float(dt_over_tcol)) and 0 < float(dt_over_tcol) <= DT_OVER_TCOL_MAX):
        raise ValueError(f"dt must be in (0, {DT_OVER_TCOL_MAX:g}] t_col (stability limit of velocity "
                         f"Verlet for the stiffest contact), got {float(dt_over_tcol):g} t_col")


class Chute(eqx.Module):
    """Grains and box of one chute (internal units).

    radius, inv_mass, inv_inertia: (N,); the first ``n_base`` grains are fixed (the base), and
    so is any grain with inv_mass = 0 (the walls of an open chute and the grains it removed,
    :mod:`granular_jax.dem.open_chute`): every force, measure and table treats
    ``inv_mass > 0`` as "mobile".
    lx: period in x [d]; lz: height of the neighbour-search box [d] (grains must stay in
    0 <= z < lz - cutoff, asserted after every chunk, so the search never wraps in z).
    """

    radius: jnp.ndarray
    inv_mass: jnp.ndarray
    inv_inertia: jnp.ndarray
    n_base: int = eqx.field(static=True)
    lx: float = eqx.field(static=True)
    lz: float = eqx.field(static=True)

    @classmethod
    def build(cls, diameters, n_base: int, lx: float, lz: float, dtype=jnp.float64, fixed=None) -> Chute:
        """``fixed``: (N,) bool, grains beyond the base that do not move (inverse mass 0)."""
        d = np.asarray(diameters, dtype=np.float64)
        mass = np.pi / 6.0 * d**3
        held = np.arange(d.size) < n_base
        if fixed is not None:
            held = held | np.asarray(fixed, bool)
        inv_m = np.where(held, 0.0, 1.0 / mass)
        inv_i = inv_m * 10.0 / d**2
        return cls(radius=jnp.asarray(0.5 * d, dtype), inv_mass=jnp.asarray(inv_m, dtype),
                   inv_inertia=jnp.asarray(inv_i, dtype), n_base=int(n_base), lx=float(lx), lz=float(lz))

    @property
    def n(self) -> int:
        return int(self.radius.shape[-1])

    @property
    def n_mobile(self) -> int:
        return self.n - self.n_base

    @property
    def mass(self):
        """Mass (pi/6) d_i^3 of every grain, base included [rho d^3]."""
        return jnp.pi / 6.0 * (2.0 * self.radius) ** 3

    @property
    def mobile(self):
        return jnp.arange(self.n) >= self.n_base

    def astype(self, dtype) -> Chute:
        return Chute(self.radius.astype(dtype), self.inv_mass.astype(dtype),
                     self.inv_inertia.astype(dtype), self.n_base, self.lx, self.lz)


def wrap_x(dx, lx):
    """Minimum-image x separation: dx - lx round(dx/lx)."""
    return dx - lx * jnp.round(dx / lx)
