"""Parameter PyTrees with the paper's values as defaults (SI units throughout).

One PyTree per concept: :class:`Material` (grains and bulk), :class:`Rheology` (mu(I) law)
and :class:`Contact` (DEM contact law, paper Table I). All fields are traced leaves, so
they can be swept with ``vmap`` and differentiated.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp

from ._checks import check_bounds, check_positive, check_range

# Documented physical ranges (lo, hi, unit, reason): checked by ``validate`` (concrete values raise
# ValueError, traced ones fail at run time naming the field) and quoted in the CLI's --help.
RANGES = dict(
    rho=(100.0, 3e4, "kg/m^3", "polymer beads ~1000 to tungsten 19300 kg/m^3"),
    d=(1e-6, 0.1, "m", "grains from 1 um, below which powders are cohesive, to 10 cm gravel"),
    phi=(0.3, 0.91, "", "below random loose packing there is no contact network, above 0.9069 the densest disc "
                        "packing"),
    g=(None, 1e4, "m/s^2", "Earth 9.81; a geotechnical centrifuge reaches ~1000 g"),
    mu_s=(None, 2.0, "", "arctan 2 = 63 deg; measured granular friction is 0.1-1.2, Table II's 0.274"),
    beta=(1e-3, 10.0, "", "Table II's 0.93, the literature's mu(I) slopes 0.1-2"),
)


def _bounded(name, value, *, floor="positive"):
    lo, hi, unit, why = RANGES[name]
    return check_bounds(name, value, lo, hi, unit, why, floor=floor)


def range_text(name) -> str:
    """'[lo, hi] unit: reason' of :data:`RANGES` (for --help texts)."""
    lo, hi, unit, why = RANGES[name]
    lo_s, hi_s = ("(0" if lo is None else f"[{lo:g}"), f"{hi:g}]"
    if name == "phi":  # the open interval of Material.validate
        lo_s, hi_s = f"({lo:g}", f"{hi:g})"
    return f"{lo_s}, {hi_s}{' ' + unit if unit else ''}: {why}"


class Material(eqx.Module):
    """Grains and bulk (paper Table II).

    rho: intrinsic grain density [kg/m^3], in [100, 3e4] (polymer beads to tungsten);
    d: mean grain diameter [m], in [1e-6, 0.1] (finer powders are cohesive; coarser is gravel);
    phi: solid (volume) fraction of the bulk [-], in (0.3, 0.91) (below random loose packing
    there is no contact network, above 0.9069 the densest disc packing; the open interval: phi
    must be strictly inside); g: gravitational acceleration [m/s^2], in (0, 1e4] (Earth 9.81, a
    geotechnical centrifuge ~1000 g). The bulk density of the continuum is ``rho * phi``.
    :meth:`validate` checks these ranges (:data:`RANGES`).
    """

    rho: float = 2500.0
    d: float = 0.75e-3
    phi: float = 0.52
    g: float = 9.81

    def validate(self) -> Material:
        """The checked material: ``ValueError`` naming a concrete bad field; traced fields
        come back with run-time checks (:mod:`granular_jax._checks`): compute with the result."""
        return dataclasses.replace(
            self,
            rho=_bounded("rho", self.rho),
            d=_bounded("d", self.d),
            phi=check_range("phi", self.phi, RANGES["phi"][0], RANGES["phi"][1], "", why=RANGES["phi"][3]),
            g=_bounded("g", self.g),
        )

    @property
    def velocity_scale(self):
        """sqrt(g d) [m/s]: the unit of velocity inside the solvers."""
        return jnp.sqrt(self.g * self.d)

    @property
    def time_scale(self):
        """sqrt(d / g) [s]: the unit of time inside the solvers."""
        return jnp.sqrt(self.d / self.g)


class Rheology(eqx.Module):
    """Linearised mu(I) law, mu(I) = mu_s + beta I (paper eq 4, Table II).

    mu_s: static friction coefficient [-], in (0, 2] (arctan 2 = 63 deg, below the solvers' 80 deg
    give-up angle; measured granular friction is 0.1-1.2); beta: mu(I) slope [-], in [1e-3, 10]
    (Table II's 0.93, the literature's 0.1-2; below 1e-3 eq 9's h_c vanishes). :meth:`validate` checks these ranges.
    """

    mu_s: float = 0.274
    beta: float = 0.93

    def validate(self) -> Rheology:
        """The checked rheology (as :meth:`Material.validate`)."""
        return dataclasses.replace(self, mu_s=_bounded("mu_s", self.mu_s), beta=_bounded("beta", self.beta))

    def mu(self, inertial_number):
        """mu(I) = mu_s + beta I (eq 4)."""
        return self.mu_s + self.beta * inertial_number


class Contact(eqx.Module):
    """DEM contact law (paper Table I, Appendix A).

    k_n, k_t: normal and tangential spring stiffness [N/m]; gamma_n, gamma_t: damping
    rates [1/s] (force = gamma * m_eff * relative velocity); mu_p: grain surface friction
    coefficient mu* [-]; polydispersity: half-width of the truncated size distribution
    (0.2 for +-20 %).
    """

    k_n: float = 5.2e5
    k_t: float = 2.6e5
    gamma_n: float = 4.9e5
    gamma_t: float = 0.0
    mu_p: float = 0.5
    polydispersity: float = 0.2

    def validate(self) -> Contact:
        check_positive("k_n", self.k_n, "N/m")
        check_positive("k_t", self.k_t, "N/m")
        for name in ("gamma_n", "gamma_t", "mu_p"):
            v = getattr(self, name)
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name} must be >= 0, got {float(v):g}")
        check_range("polydispersity", self.polydispersity, 0.0, 1.0, open_=False)
        return self

    def scaled(self, stiffness_scale: float) -> Contact:
        """Divide k_n and k_t by ``stiffness_scale`` and gamma by its square root.

        The restitution coefficient (which depends on gamma_n / omega_0 with
        omega_0 = sqrt(k_n / m_eff)) is unchanged; the collision time grows by
        sqrt(stiffness_scale), and so does the stable time step.
        """
        check_positive("stiffness_scale", stiffness_scale)
        s = float(stiffness_scale)
        return Contact(
            k_n=self.k_n / s,
            k_t=self.k_t / s,
            gamma_n=self.gamma_n / math.sqrt(s),
            gamma_t=self.gamma_t / math.sqrt(s),
            mu_p=self.mu_p,
            polydispersity=self.polydispersity,
        )

    def restitution(self, m_eff: float):
        """Normal restitution of the linear spring-dashpot for effective mass m_eff [kg].

        e = exp(-pi * (gamma_n / 2) / omega), omega = sqrt(k_n / m_eff - gamma_n^2 / 4).
        """
        omega = jnp.sqrt(self.k_n / m_eff - 0.25 * self.gamma_n**2)
        return jnp.exp(-jnp.pi * 0.5 * self.gamma_n / omega)

    def collision_time(self, material: Material):
        """t_col = d sqrt(rho / E) with E = k_n / d [s] (Appendix A)."""
        young = self.k_n / material.d
        return material.d * jnp.sqrt(material.rho / young)
