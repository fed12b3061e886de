"""mu(I) rheology, the nonlocal granular fluidity (NGF) rheology, and the quasi-static theory of the
inclined layer (paper eqs 5-9; NGF: Kamrin & Koval, PRL 108, 178301, 2012; Henann & Kamrin, PNAS 110,
6730, 2013; for inclines Kamrin & Henann, Soft Matter 11, 179, 2015).

All functions take SI quantities, are pure jax.numpy, differentiable and vmappable.
Angles are in radians unless a name ends in ``_deg``. Inputs are checked
(:mod:`granular_jax._checks`): a concrete bad value raises ``ValueError`` naming the
parameter and its range; inside jit/vmap/grad the same message is raised at run time.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ._checks import _traced, check_bounds, check_finite, check_positive, check_range
from .params import Material, Rheology, _bounded
from .protocol import THETA_LIMIT_DEG

# The NGF parameters' physical ranges (lo, hi, unit, reason), as params.RANGES.
NONLOCAL_RANGES = dict(
    A=(None, 10.0, "", "0 is the local model; fits to glass beads and sand give 0.4-0.9"),
    t0=(None, 1.0, "s", "a grain-scale relaxation time, d sqrt(rho / P) ~ 1e-4-1e-2 s"),
    g_min=(None, 1e-2, "1/s", "a seed, not a flow: its creep g_min mu h stays below the DEM's 7e-4 m/s stop "
                               "threshold up to h = 150 d"),
)

_HALF_PI = 0.5 * math.pi


def _angle(name, theta):
    return check_range(name, theta, -_HALF_PI, _HALF_PI, "rad")


def inertial_number(shear_rate, sigma_zz, material: Material = Material()):
    """I = |du/dz| d sqrt(rho / sigma_zz)  (eq 5). shear_rate [1/s], sigma_zz [Pa]."""
    shear_rate = check_finite("shear_rate", shear_rate)
    sigma_zz = check_positive("sigma_zz", sigma_zz, "Pa")
    material = material.validate()
    return jnp.abs(shear_rate) * material.d * jnp.sqrt(material.rho / sigma_zz)


def steady_velocity(z, theta, h, rheology: Rheology = Rheology(), material: Material = Material()):
    """Steady Bagnold profile u(z) [m/s] on a slope theta [rad] (eq 6).

    u(z) = 2 (tan theta - mu_s) sqrt(phi g cos theta) / (3 beta d) [h^{3/2} - (h - z)^{3/2}]
    for tan theta > mu_s, and 0 otherwise. z, h in m; 0 <= z <= h.
    """
    h, theta, z = check_positive("h", h, "m"), _angle("theta", theta), check_finite("z", z)
    return _steady_velocity(z, theta, h, rheology.validate(), material.validate())


def _steady_velocity(z, theta, h, rheology: Rheology, material: Material):
    """eq 6 without the input checks (for fits, whose trial steps may leave the domain and
    are then rejected on their non-finite or larger loss rather than raising)."""
    excess = jnp.maximum(jnp.tan(theta) - rheology.mu_s, 0.0)
    pref = 2.0 * excess * jnp.sqrt(material.phi * material.g * jnp.cos(theta)) / (3.0 * rheology.beta * material.d)
    depth = jnp.clip(h - z, 0.0, None)
    return pref * (h**1.5 - depth**1.5)


def steady_surface_velocity(theta, h, rheology: Rheology = Rheology(), material: Material = Material()):
    """u(h) of eq 6 [m/s]: the quasi-static surface velocity on a slope theta [rad]."""
    h, theta = check_positive("h", h, "m"), _angle("theta", theta)
    return _steady_surface_velocity(theta, h, rheology.validate(), material.validate())


def _steady_surface_velocity(theta, h, rheology: Rheology, material: Material):
    """u(h) of eq 6 without the input checks (see :func:`_steady_velocity`)."""
    return _steady_velocity(h, theta, h, rheology, material)


def theta_stop_qs(rheology: Rheology = Rheology()):
    """Quasi-static stopping angle arctan(mu_s) [rad] (eq 6 with u_t = 0)."""
    return jnp.arctan(rheology.validate().mu_s)


def theta_start_qs(h, u_t, rheology: Rheology = Rheology(), material: Material = Material(),
                   theta_limit_deg: float = THETA_LIMIT_DEG):
    """Quasi-static starting angle [rad]: the root of eq 7, u(h; theta) = u_t; NaN ("not detected",
    as the transient solves report it) where the layer does not reach u_t below the give-up angle
    ``theta_limit_deg`` (default the solvers' 80 deg): u(h; theta_limit) < u_t.

    h [m], u_t [m/s] > 0. u(h; theta) grows monotonically on (arctan mu_s, pi/2) (its
    derivative is proportional to the bracket of eq 8, which is positive), so the root is
    unique and is found by bisection in log x, x = tan(theta) - mu_s. The bracket is exact for
    every input: the upper end is the give-up angle, the lower end log(u_t / C) - 1 with C the
    largest prefactor of eq 6 (at arctan mu_s), where the residual is <= -1. The gradient comes
    from the implicit function theorem (optimistix ImplicitAdjoint).
    """
    h, u_t = check_positive("h", h, "m"), check_positive("u_t", u_t, "m/s")
    rheology, material = rheology.validate(), material.validate()
    h, u_t = jnp.asarray(h, dtype=float), jnp.asarray(u_t, dtype=float)
    mu_s = jnp.asarray(rheology.mu_s, dtype=float)
    log_hi = jnp.log(jnp.tan(jnp.deg2rad(theta_limit_deg)) - mu_s)

    def log_u(log_x, h_):
        theta = jnp.arctan(mu_s + jnp.exp(log_x))
        return jnp.log(_steady_surface_velocity(theta, h_, rheology, material))

    def residual(log_x, args):
        h_, target = args
        return log_u(log_x, h_) - target

    def one(h_, u_):
        # largest eq-6 prefactor C (at theta = arctan mu_s, cos largest): u <= x C for every theta
        theta_s = jnp.arctan(mu_s)
        c_max = 2.0 * jnp.sqrt(material.phi * material.g * jnp.cos(theta_s)) * h_**1.5 / (3.0 * rheology.beta
                                                                                          * material.d)
        top = log_u(log_hi, h_)
        reached = top > jnp.log(u_)
        lo = jnp.minimum(jnp.log(u_) - jnp.log(c_max), log_hi) - 1.0
        # not reached: solve a stand-in with a root inside the bracket, report NaN
        target = jnp.where(reached, jnp.log(u_), log_u(log_hi - 1.0, h_))
        lo = jnp.where(reached, lo, log_hi - 2.0)
        sol = optx.root_find(
            residual, optx.Bisection(rtol=1e-12, atol=1e-12), 0.5 * (lo + log_hi), args=(h_, target),
            options=dict(lower=lo, upper=log_hi), max_steps=512, throw=False,
        )
        return jnp.where(reached, jnp.arctan(mu_s + jnp.exp(sol.value)), jnp.nan)

    shape = jnp.broadcast_shapes(jnp.shape(h), jnp.shape(u_t))
    hb, ub = jnp.broadcast_to(h, shape).ravel(), jnp.broadcast_to(u_t, shape).ravel()
    return jax.vmap(one)(hb, ub).reshape(shape)


def critical_thickness(theta_dot, rheology: Rheology = Rheology(), material: Material = Material()):
    """Critical thickness h_c [m] of eq 9: h_c^{3/2} = beta d / |theta_dot| sqrt(g / phi).

    theta_dot is the inclination rate in rad/s (the dimensionally consistent form). The
    paper's Fig. 3 marks h_c as if theta_dot were entered in deg/s; to reproduce that
    reading pass ``theta_dot = rate_deg_s`` (a number in deg/s used as if it were rad/s),
    as :func:`critical_thickness_deg_reading` does.
    """
    theta_dot = check_finite("theta_dot", theta_dot)
    rheology, material = rheology.validate(), material.validate()
    h_c_32 = rheology.beta * material.d / jnp.abs(theta_dot) * jnp.sqrt(material.g / material.phi)
    return h_c_32 ** (2.0 / 3.0)


def critical_thickness_deg_reading(rate_deg_s, rheology: Rheology = Rheology(), material: Material = Material()):
    """h_c [m] as the paper's Fig. 3 marks it: eq 9 with theta_dot entered in deg/s."""
    return critical_thickness(check_finite("rate_deg_s", rate_deg_s), rheology, material)


def inertia_rate_threshold(h, theta, rheology: Rheology = Rheology(), material: Material = Material()):
    """Rate [rad/s] above which inertia matters (eq 8, with its angular factor kept):

    |theta_dot| > beta d / h^{3/2} sqrt(g / phi) sqrt(cos theta) / [1/cos theta - (tan theta - mu_s) sin theta / 2].
    """
    h, theta = check_positive("h", h, "m"), _angle("theta", theta)
    rheology, material = rheology.validate(), material.validate()
    bracket = 1.0 / jnp.cos(theta) - 0.5 * (jnp.tan(theta) - rheology.mu_s) * jnp.sin(theta)
    scale = rheology.beta * material.d / h**1.5 * jnp.sqrt(material.g / material.phi)
    return scale * jnp.sqrt(jnp.cos(theta)) / bracket


class Nonlocal(Rheology):
    """Nonlocal granular fluidity (NGF) rheology: a :class:`Rheology` with a fluidity field g(z, t).

    tau = P (du/dz) / g, i.e. du/dz = g mu with mu = |tau| / P, and the dynamic fluidity equation
    (the steady form of Henann & Kamrin 2013 with the dynamic term t0 dg/dt of Kamrin & Henann 2015)

        t0 dg/dt = A^2 d^2 d2g/dz2 - (mu_s - mu) g - b mu sqrt(rho d^2 / P) g^2,

    with b = ``beta`` (its homogeneous steady state is mu = mu_s + beta I, eq 4) and mu from the
    current stress (not tan theta: ramps are transient). Boundary conditions on the incline: g = 0 at
    the rough base, dg/dz = 0 at the free surface (the choice for a rough incline with a free surface
    in Kamrin & Henann 2015, whose stopping-height formula :func:`h_stop` reproduces; only that paper's
    abstract could be consulted while writing this, so the choice is stated here, not quoted).

    mu_s, beta: as :class:`Rheology`; A: nonlocal amplitude [-] (glass beads: A = 0.48 with mu_s =
    0.3819, b = 0.9377, Henann & Kamrin 2013; range [0, 10]); t0: fluidity time scale [s] (in [0, 1]:
    a grain-scale relaxation time; it does not change :func:`h_stop`; t0 = 0 makes the fluidity
    quasi-static); g_min: fluidity floor [1/s] (in [0, 1e-2]: a seed, not a flow): the
    implicit step keeps g >= g_min, the seed from which a start ramp grows (a layer at g = 0 is rigid
    exactly and never starts; the floor's creep, about g_min mu h, is far below any detection
    threshold). With A = 0 and t0 = 0 the model is the local mu(I) model exactly (g = g_loc).
    """

    A: float = 0.48
    t0: float = 1e-3
    g_min: float = 1e-6

    def validate(self) -> Nonlocal:
        """The checked rheology (as :meth:`Material.validate`)."""
        return dataclasses.replace(
            self, mu_s=_bounded("mu_s", self.mu_s), beta=_bounded("beta", self.beta),
            **{k: check_bounds(k, getattr(self, k), lo, hi, unit, why, floor="nonnegative")
               for k, (lo, hi, unit, why) in NONLOCAL_RANGES.items()},
        )


def h_stop(theta_deg, rheology: Rheology = Nonlocal(), material: Material = Material()):
    """Thinnest layer [m] that flows steadily at theta_deg [deg] under the NGF rheology (inf where
    tan theta <= mu_s; 0 for the local model, A = 0, above arctan mu_s).

    Derivation (the linear stability argument of Kamrin & Henann 2015): at rest the stress is
    static, so mu = tan theta at every depth. Linearised about g = 0 (the g^2 term drops) the fluidity equation is

        t0 dg/dt = A^2 d^2 d2g/dz2 + (tan theta - mu_s) g,   g(0) = 0,  dg/dz(h) = 0,

    with constant coefficients. Its modes are sin((2k + 1) pi z / (2 h)), growing at the rate
    [(tan theta - mu_s) - A^2 d^2 (2k + 1)^2 pi^2 / (4 h^2)] / t0. g = 0 is unstable (the layer
    flows; the g^2 term saturates the growing mode into the steady flowing branch, which bifurcates
    from g = 0 exactly there) iff the k = 0 mode grows:

        h > h_stop(theta) = pi A d / (2 sqrt(tan theta - mu_s)),

    independent of t0 and b. The solver's grid (fluidity at the n cell faces, ghost values for the
    two boundary conditions) has the discrete eigenvalue (4 n^2 / h^2) sin^2(pi / (4 n)) in place of
    pi^2 / (4 h^2): relative difference pi^2 / (48 n^2), 5e-5 in h_stop at n = 64.
    """
    theta = jnp.deg2rad(check_range("theta", theta_deg, -90.0, 90.0, "deg"))
    rheology, material = rheology.validate(), material.validate()
    A = getattr(rheology, "A", 0.0)
    excess = jnp.tan(theta) - rheology.mu_s
    safe = jnp.where(excess > 0, excess, 1.0)
    return jnp.where(excess > 0, 0.5 * jnp.pi * A * material.d / jnp.sqrt(safe), jnp.inf)


# The Pouliquen-Forterre law's ranges (lo, hi, unit, reason); zeta2 > zeta1 and zeta1 <= zeta3 <= zeta2 on top.
PF_RANGES = dict(
    zeta1_deg=(0.0, 80.0, "deg", "the dynamic angle of a thick flow; glass beads 21 deg"),
    zeta2_deg=(0.0, 80.0, "deg", "the angle above which no layer stops; glass beads 30.7 deg"),
    zeta3_deg=(0.0, 80.0, "deg", "the static angle of a thick layer; glass beads 22.2 deg"),
    beta=(0.0, 10.0, "", "the flow rule's slope Fr = beta h / h_stop; glass beads 0.136"),
    L_m=(0.0, 1.0, "m", "the flow rule's length, a few grain diameters; glass beads 0.65 mm"),
    gamma=(0.0, 10.0, "", "the offset of Edwards et al. 2017's flow rule; 0 in Edwards & Gray 2015"),
    kappa=(0.0, 1.0, "", "the exponent of the intermediate branch; 1e-3 in Edwards & Gray 2015"),
)


def _check_order(name, value, lo, hi, lo_name, hi_name, unit="deg"):
    """``value`` with lo <= value <= hi checked (lo, hi: other fields, possibly traced)."""
    msg = f"{name} must be in [{lo_name}, {hi_name}] {unit}"
    if _traced((value, lo, hi)):
        v = jnp.asarray(value, dtype=float)
        return eqx.error_if(v, (v < lo) | (v > hi), msg + " (a traced value, inside jit/vmap/grad)")
    if not float(lo) <= float(value) <= float(hi):
        raise ValueError(f"{msg} = [{float(lo):g}, {float(hi):g}], got {float(value):g}")
    return value


class PouliquenForterre(eqx.Module):
    """Pouliquen & Forterre's basal friction law with h_stop(theta), in the form of Edwards & Gray
    (JFM 762, 2015; the offset gamma of Edwards et al., JFM 823, 2017): the friction
    coefficient mu = |tau_b| / (rho phi g h cos theta) of a depth-averaged layer of thickness h [m]
    moving at the Froude number Fr = |u| / sqrt(g h cos theta),

        dynamic,      Fr >= beta:    mu_d(h, Fr) = tan z1 + (tan z2 - tan z1) / (beta h / (L (Fr + gamma)) + 1),
        intermediate, 0 < Fr < beta: mu = (Fr / beta)^kappa (mu_d(h, beta) - mu_s(h)) + mu_s(h),
        static,       Fr = 0:        |mu| <= mu_s(h) = tan z3 + (tan z2 - tan z1) / (h / L + 1).

    Consequences (the closed forms the tests check): a steady uniform flow on a slope theta has
    mu_d = tan theta, i.e. the flow rule Fr = beta h / h_stop(theta) - gamma, with

        h_stop(theta) = L (tan z2 - tan theta) / (tan theta - tan z1)   (tan z1 < tan theta < tan z2),

    the thinnest layer that flows steadily (it is the deposit of a drained layer, for gamma = 0 where
    Fr = beta at h_stop); a layer at rest starts when tan theta > mu_s(h), theta_start(h) =
    arctan mu_s(h). Below tan z1 nothing flows steadily, above tan z2 nothing stops.

    zeta1_deg < zeta2_deg in (0, 80) deg, zeta3_deg in [zeta1_deg, zeta2_deg] (so mu_s(h) >= mu_d(h,
    beta) for gamma = 0: the intermediate branch weakens from mu_s to mu_d); beta in (0, 10]; L_m
    in (0, 1] m; gamma in [0, 10]; kappa in (0, 1]. All fields are traced leaves (vmap, grad).
    """

    zeta1_deg: float = 21.0
    zeta2_deg: float = 30.7
    zeta3_deg: float = 22.2
    beta: float = 0.136
    L_m: float = 0.65e-3
    gamma: float = 0.0
    kappa: float = 1e-3

    def validate(self) -> PouliquenForterre:
        """The checked law: ``ValueError`` naming a concrete bad field and its range; traced
        fields come back with run-time checks (:mod:`granular_jax._checks`)."""
        checked = {}
        for k, (lo, hi, unit, why) in PF_RANGES.items():
            floor = "nonnegative" if k == "gamma" else "positive"
            checked[k] = check_bounds(k, getattr(self, k), None if lo == 0.0 else lo, hi, unit, why, floor=floor)
        z1, z2 = checked["zeta1_deg"], checked["zeta2_deg"]
        if _traced((z1, z2)):
            z2 = eqx.error_if(jnp.asarray(z2, dtype=float), jnp.asarray(z2) <= jnp.asarray(z1),
                              "zeta2_deg must be > zeta1_deg (a traced value, inside jit/vmap/grad)")
        elif not float(z2) > float(z1):
            raise ValueError(f"zeta2_deg must be > zeta1_deg = {float(z1):g} deg (h_stop(theta) needs tan z1 < "
                             f"tan theta < tan z2), got {float(z2):g}")
        checked["zeta2_deg"] = z2
        checked["zeta3_deg"] = _check_order("zeta3_deg", checked["zeta3_deg"], z1, z2, "zeta1_deg", "zeta2_deg")
        return dataclasses.replace(self, **checked)

    # ------------------------------------------------------------------ the law (h and L_m in m)

    @property
    def tan1(self):
        return jnp.tan(jnp.deg2rad(self.zeta1_deg))

    @property
    def tan2(self):
        return jnp.tan(jnp.deg2rad(self.zeta2_deg))

    @property
    def tan3(self):
        return jnp.tan(jnp.deg2rad(self.zeta3_deg))

    def mu_static(self, h):
        """mu_s(h) = tan z3 + (tan z2 - tan z1) / (h / L + 1); h [m]."""
        return self.tan3 + (self.tan2 - self.tan1) / (h / self.L_m + 1.0)

    def mu_dynamic(self, h, froude):
        """mu_d(h, Fr) = tan z1 + (tan z2 - tan z1) / (beta h / (L (Fr + gamma)) + 1); h [m]."""
        s = froude + self.gamma
        return self.tan1 + (self.tan2 - self.tan1) * self.L_m * s / (self.beta * h + self.L_m * s)

    def mu(self, h, froude):
        """The friction coefficient of a moving layer (Fr > 0; at Fr = 0 the static bound mu_s(h))."""
        fr = jnp.abs(froude)
        ms, mdb = self.mu_static(h), self.mu_dynamic(h, self.beta)
        w = jnp.clip(fr / self.beta, 0.0, 1.0)
        inter = ms + jnp.where(w > 0, jnp.where(w > 0, w, 1.0) ** self.kappa, 0.0) * (mdb - ms)
        return jnp.where(fr >= self.beta, self.mu_dynamic(h, fr), inter)

    def h_stop(self, theta):
        """h_stop(theta) [m] = L (tan z2 - tan theta) / (tan theta - tan z1) on a slope theta [rad]
        (inf at or below zeta1, 0 at or above zeta2)."""
        t = jnp.tan(theta)
        below, above = t <= self.tan1, t >= self.tan2
        safe = jnp.where(below | above, 0.5 * (self.tan1 + self.tan2), t)
        h = self.L_m * (self.tan2 - safe) / (safe - self.tan1)
        return jnp.where(below, jnp.inf, jnp.where(above, 0.0, h))

    def froude_steady(self, h, theta):
        """Fr of the steady uniform flow of thickness h [m] on theta [rad] on the dynamic branch:
        Fr = beta h / h_stop(theta) - gamma (valid where it is >= beta)."""
        return self.beta * h / self.h_stop(theta) - self.gamma

    def theta_start(self, h):
        """The angle [rad] above which a layer of thickness h [m] at rest starts: arctan mu_s(h)."""
        return jnp.arctan(self.mu_static(h))
