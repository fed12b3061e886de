"""The depth-averaged mu(I) (Saint-Venant) equations of the open chute and their numerics.

Depth-averaged mu(I) (Saint-Venant) on 0 <= x <= L in the slope frame, dimensionless as the
depth-resolved model (lengths in d, time in sqrt(d/g), velocity in sqrt(g d)): h(x, t) the
thickness, q = h u the flux, u the depth-averaged velocity,

    h_t + q_x = 0,
    q_t + (q^2 / h + cos(theta) h^2 / 2)_x = h sin(theta) - h cos(theta) mu(I) sgn(u),
    mu(I) = mu_s + beta I,   I = 5 u / (2 h sqrt(phi h cos(theta)))           (Bagnold profile)

(momentum shape factor 1, earth-pressure coefficient 1). The Bagnold profile of eq 6 gives the
depth-averaged base inertial number I = 5 d u / (2 h sqrt(phi g h cos theta)), the same steady
state as eq 6 (tan theta = mu(I)), and the surface velocity u_s = 5 u / 3.

Discretisation (method of lines): N cells of width dx = L / N, cell averages (h_i, q_i);
HLL fluxes with Einfeldt wave speeds u -+ sqrt(h cos theta) (positivity-preserving, dry cells
allowed). The bed is flat in the slope frame, so hydrostatic reconstruction of a bed step is the
identity; what has to stay balanced are the Coulomb-held states at rest, and there HLL's
numerical mass diffusion -s/2 (h_R - h_L) would let a non-uniform deposit creep with u = 0.
So a face between two cells at rest (u = 0 exactly, which the exact friction step gives) carries
no mass and the mean hydrostatic pressure cos(theta) (h_L^2 + h_R^2) / 4: a layer at rest stays
exactly at rest as long as friction can hold it, uniform or not (well-balanced for rest).
Upper end x = 0 closed (mirror ghost cell), lower end x = L open, ``outlet``:

- ``"free"``: free outflow, a zero-gradient ghost (waves leave, a layer at rest stays at rest);
- ``"lip"``: grains fall off the end (a dry ghost cell): the edge is a dam break, so the lower
  end of a layer erodes even below arctan(mu_s) (the motion then starts at the lower end).

The time step (:class:`OpenChuteEuler`, a diffrax solver as ``ViscoplasticEuler``) is explicit for
the fluxes and exact (backward Euler) for gravity and the set-valued friction, cell by cell:
with v = (q + dt F) / h_1 + dt sin(theta),

    u_1 = sgn(v) max(|v| - dt mu_s cos(theta), 0) / (1 + dt k h_1^(-3/2)),
    k = 5 beta sqrt(cos theta) / (2 sqrt(phi)),

the closed-form solution of the implicit step (the semismooth step of ``model`` on one cell,
whose yield pattern is found in one evaluation). A cell whose driving force is below the
Coulomb limit ends the step exactly at rest; diffrax does the adaptive stepping (PID on the
trapezoidal error estimate, capped by the CFL bound), the detection events with root finding,
saving and the adjoint.

With ``OpenChuteArgs.pf`` (a :class:`PFCell`) the basal friction is instead the Pouliquen-Forterre
law of :class:`granular_jax.rheology.PouliquenForterre` (Edwards & Gray 2015),
h cos(theta) mu(h, Fr) sgn(u) with Fr = |u| / sqrt(h cos theta) and the static branch
|mu| <= mu_s(h) at u = 0, stepped as exactly (:meth:`PFCell.step`: rest where admissible, else a
closed-form root on the dynamic branch or a few Newton steps on the intermediate one). No
depth-averaged viscous term is added: the system stays hyperbolic with a source for every state
(well posed), and the exact step is single-valued; Gray & Edwards's (JFM 755, 2014) viscosity
would give roll waves a short-wave cutoff, which the deposits here do not need (their grid
convergence is tested in tests/test_pouliquen.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from ..protocol import Protocol
from .solver import AbstractFirstOrderStep

SURFACE_FACTOR = 5.0 / 3.0  # u_s / u of the Bagnold profile (eq 6)
H_DRY = 1e-9  # d: a cell thinner than this is dry (velocity 0)
OUTLETS = ("free", "lip")


class OpenChuteArgs(eqx.Module):
    """Dimensionless inputs of one run (traced leaves: they vmap and differentiate).

    H0: h_start / d; dx: cell width / d; mu_s, beta, phi; protocol: time in sqrt(d/g);
    t_detect: the time at which the tilt stops (inf while ramping): theta = protocol.theta(t,
    t_detect); pf: None for mu(I), else the Pouliquen-Forterre law (:class:`PFCell`, lengths in d),
    which then replaces mu_s and beta.
    """

    H0: jax.Array
    dx: jax.Array
    mu_s: jax.Array
    beta: jax.Array
    phi: jax.Array
    protocol: Protocol
    t_detect: jax.Array
    pf: PFCell | None = None

    def theta(self, t):
        return self.protocol.theta(t, self.t_detect)


def _sqrt0(x):
    """sqrt(max(x, 0)) with a finite derivative at 0 (dry cells)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def velocity(h, q):
    wet = h > H_DRY
    return jnp.where(wet, q / jnp.where(wet, h, 1.0), 0.0)


def _hll(hL, uL, hR, uR, cos_t):
    """HLL flux (mass, momentum) between states L and R (Einfeldt speeds; dry states allowed)."""
    cL, cR = _sqrt0(cos_t * hL), _sqrt0(cos_t * hR)
    sL = jnp.minimum(uL - cL, uR - cR)
    sR = jnp.maximum(uL + cL, uR + cR)
    sL = jnp.where(hL <= H_DRY, uR - 2 * cR, sL)  # a dry left state: the wet front's speed
    sR = jnp.where(hR <= H_DRY, uL + 2 * cL, sR)
    fL = (hL * uL, hL * uL**2 + 0.5 * cos_t * hL**2)
    fR = (hR * uR, hR * uR**2 + 0.5 * cos_t * hR**2)
    UL, UR = (hL, hL * uL), (hR, hR * uR)
    width = sR - sL
    ok = width > 0
    width = jnp.where(ok, width, 1.0)
    out = []
    for a, b, ua, ub in zip(fL, fR, UL, UR):
        mid = (sR * a - sL * b + sL * sR * (ub - ua)) / width
        out.append(jnp.where(ok, jnp.where(sL >= 0, a, jnp.where(sR <= 0, b, mid)), 0.0))
    return out


def fluxes(h, q, theta, outlet: str):
    """Face fluxes (mass, momentum), each (N+1,): wall, interior faces, outlet (module docstring)."""
    cos_t = jnp.cos(theta)
    u = velocity(h, q)
    if outlet == "free":
        h_out, u_out = h[-1:], u[-1:]
    else:
        h_out, u_out = jnp.zeros_like(h[-1:]), jnp.zeros_like(u[-1:])
    hh = jnp.concatenate([h[:1], h, h_out])
    uu = jnp.concatenate([-u[:1], u, u_out])
    fh, fq = _hll(hh[:-1], uu[:-1], hh[1:], uu[1:], cos_t)
    # faces between two cells at rest: no mass, the mean hydrostatic pressure (well-balanced rest)
    rest = (uu[:-1] == 0) & (uu[1:] == 0)
    if outlet == "lip":
        rest = rest.at[-1].set(False)  # the lip is never at rest: its ghost is dry
    fh = jnp.where(rest, 0.0, fh)
    fq = jnp.where(rest, 0.25 * cos_t * (hh[:-1] ** 2 + hh[1:] ** 2), fq)
    return fh, fq


NEWTON_ITERATIONS = 8
"""Safeguarded Newton steps of :meth:`PFCell.step` on the intermediate branch (round-off after 3, measured)."""


class PFCell(eqx.Module):
    """The Pouliquen-Forterre law of :class:`granular_jax.rheology.PouliquenForterre`, dimensionless
    (L in d, velocities in sqrt(g d)), and its exact backward-Euler step on one cell.

    The implicit step u_1 + dt cos(theta) mu(h_1, |u_1| / c) sgn(u_1) = v (c = sqrt(h_1 cos theta),
    the static branch a set [-mu_s, mu_s] at u_1 = 0) is solved for U = |u_1| >= 0:

    - rest, U = 0, wherever rest solves it: |v| <= dt cos(theta) mu_s(h_1) (a layer at rest starts
      exactly when tan theta > mu_s(h); a decelerating one stops at the step where rest becomes
      admissible);
    - otherwise the unique positive root of f(U) = U + a mu(h_1, U / c) = |v|, a = dt cos theta:
      f is increasing on the dynamic branch (Fr >= beta), where with s = U / c + gamma the
      equation is the quadratic c L s^2 + (c beta h + K L + a (tan z2 - tan z1) L) s + K beta h = 0,
      K = a tan z1 - |v| - c gamma < 0, whose positive root is taken in closed form; if that root
      has Fr < beta, the root lies on the intermediate branch, g(w) = beta c w - a D w^kappa = |v|
      - a mu_s, w = Fr / beta in (0, 1), D = mu_s - mu_d(h, beta): for D >= 0 (gamma = 0) g is
      convex with g(0) = 0, so the root of g = R > 0 is unique and :data:`NEWTON_ITERATIONS`
      safeguarded Newton steps from w = 1 find it to round-off; for D < 0 (gamma > 0, thin layers)
      g is increasing and concave, Newton runs from the left, or in y = w^kappa where the root is
      below double precision's reach in w; one more Newton step outside ``stop_gradient`` gives
      the derivative of the root by the implicit function theorem.

    For |v| <= a mu_s a decelerating layer has at most two more roots on the weakening
    intermediate branch (g(w) <= 0 there): rest is taken. No regularisation: u_1 is exactly 0 at rest.
    """

    tan1: jax.Array
    tan2: jax.Array
    tan3: jax.Array
    beta: jax.Array
    L: jax.Array
    gamma: jax.Array
    kappa: jax.Array

    def mu_static(self, h):
        return self.tan3 + (self.tan2 - self.tan1) / (h / self.L + 1.0)

    def mu_dynamic(self, h, froude):
        s = froude + self.gamma
        return self.tan1 + (self.tan2 - self.tan1) * self.L * s / (self.beta * h + self.L * s)

    def step(self, h1, v, dt, theta1):
        """u_1 of the implicit step (class docstring); h1, v of shape (N,), dt, theta1 scalars."""
        cos_t = jnp.cos(theta1)
        wet = h1 > H_DRY
        h = jnp.where(wet, h1, 1.0)
        c = jnp.sqrt(h * cos_t)
        a = dt * cos_t
        av = jnp.abs(v)
        ms = self.mu_static(h)
        moves = wet & (av > a * ms)
        dz = self.tan2 - self.tan1
        # dynamic branch: the positive root of the quadratic in s = Fr + gamma (stable form)
        K = jnp.minimum(a * self.tan1 - av - c * self.gamma, -1e-300)
        B = c * self.beta * h + K * self.L + a * dz * self.L
        disc = B**2 - 4.0 * c * self.L * K * self.beta * h
        s = -2.0 * K * self.beta * h / (B + jnp.sqrt(disc))
        fr_dyn = s - self.gamma
        # intermediate branch: g(w) = beta c w - a D w^kappa - R = 0 on (0, 1) (elsewhere R is set so
        # that the root is w = 1); D >= 0 (weakening): g convex, Newton from w = 1; D < 0
        # (strengthening, gamma > 0, thin layers): g concave, Newton from w_L = (R + a D) / (beta c)
        # where that is > 0, else in y = w^kappa, g(y) = beta c y^(1/kappa) - a D y - R, convex,
        # from y = R / (-a D): monotone from either side, kept inside the bracket [0, 1].
        D = ms - self.mu_dynamic(h, self.beta)
        bc = self.beta * c
        inter = moves & (fr_dyn < self.beta)
        aD = a * D
        R = jnp.where(inter, av - a * ms, bc - aD)
        in_y = inter & (D < 0) & (R <= -aD)
        R_w = jnp.where(in_y, bc - aD, R)
        R_y = jnp.where(in_y, R, bc - aD)
        k = self.kappa

        def g_w(w, bc, aD, R):
            return bc * w - aD * w**k - R

        def n_w(w, bc, aD, R):
            return w - g_w(w, bc, aD, R) / (bc - aD * k * w ** (k - 1.0))

        def g_y(y, bc, aD, R):
            return bc * y ** (1.0 / k) - aD * y - R

        def n_y(y, bc, aD, R):
            return y - g_y(y, bc, aD, R) / (bc / k * y ** (1.0 / k - 1.0) - aD)

        def solve(g, newton, x0, coef):
            frozen = jax.lax.stop_gradient(coef)

            def body(_, st):
                x, lo, hi = st
                gx = g(x, *frozen)
                lo, hi = jnp.where(gx < 0, x, lo), jnp.where(gx >= 0, x, hi)
                xn = newton(x, *frozen)
                ok = (xn >= lo) & (xn <= hi) & jnp.isfinite(xn)
                return jnp.where(ok, xn, 0.5 * (lo + hi)), lo, hi

            x0 = jax.lax.stop_gradient(x0)
            x, _, _ = jax.lax.fori_loop(0, NEWTON_ITERATIONS, body, (x0, jnp.zeros_like(x0), jnp.ones_like(x0)))
            return x

        one = jnp.ones_like(h)
        w_left = jnp.clip((R_w + aD) / bc, 0.0, 1.0)
        w0 = jnp.where(inter & (D < 0) & ~in_y, w_left, one)
        w = solve(g_w, n_w, w0, (bc, aD, R_w))
        w = jax.lax.stop_gradient(jnp.where(inter & ~in_y & (w > 0), w, 1.0))
        w = n_w(w, bc, aD, R_w)  # one step outside stop_gradient: the implicit-function-theorem derivative
        y0 = jnp.where(in_y, jnp.clip(R_y / jnp.where(in_y, -aD, 1.0), 0.0, 1.0), one)
        y = solve(g_y, n_y, y0, (bc, aD, R_y))
        y = jax.lax.stop_gradient(jnp.where(in_y & (y > 0), y, 1.0))
        w = jnp.where(in_y, n_y(y, bc, aD, R_y) ** (1.0 / k), w)
        fr = jnp.where(inter, self.beta * w, fr_dyn)
        U = jnp.where(moves, c * fr, 0.0)
        return jnp.sign(v) * U


def rest_onset_theta(h, dx, pf: PFCell, outlet: str):
    """tan(theta) at which a layer h (N,) at rest (q = 0 in every cell) first leaves rest under the
    Pouliquen-Forterre law on a rising ramp, or inf where it cannot be told from h alone.

    At rest every face carries the mean hydrostatic pressure p = cos(theta) (h_L^2 + h_R^2) / 4
    (:func:`fluxes`; wall and free outlet: zero-gradient ghosts), so the exact step keeps cell i at
    rest while |tan theta - P_i| <= mu_s(h_i), P_i = (p_{i+1/2} - p_{i-1/2}) / (dx h_i cos theta):
    the layer leaves rest at tan theta = min_i (P_i + mu_s(h_i)) over the wet cells. Closed form in
    h and the law, so differentiable: the solve can start there, and an onset that the stepping
    would place only to within one step (a switch reverse mode does not see: the layer jumps from
    rest to the weak dynamic friction, so nothing after it depends on zeta3) moves with the law.
    With the ``lip`` outlet the last cell is never at rest (inf: no shortcut)."""
    if outlet != "free":
        return jnp.full_like(h[0], jnp.inf)
    wet = h > H_DRY
    hh = jnp.concatenate([h[:1], h, h[-1:]])
    p = 0.25 * (hh[:-1] ** 2 + hh[1:] ** 2)
    P = (p[1:] - p[:-1]) / (dx * jnp.where(wet, h, 1.0))
    return jnp.min(jnp.where(wet, P + pf.mu_static(jnp.where(wet, h, 1.0)), jnp.inf))


def _friction_step(h1, v, dt, theta1, args: OpenChuteArgs):
    """Exact backward-Euler Coulomb + mu(I) friction on one cell (module docstring): u_1; with
    ``args.pf`` the Pouliquen-Forterre step :meth:`PFCell.step`."""
    if args.pf is not None:
        return args.pf.step(h1, v, dt, theta1)
    cos_t = jnp.cos(theta1)
    k = 5.0 * args.beta * jnp.sqrt(cos_t) / (2.0 * jnp.sqrt(args.phi))
    hs = jnp.maximum(h1, H_DRY)
    u1 = jnp.sign(v) * jnp.maximum(jnp.abs(v) - dt * args.mu_s * cos_t, 0.0) / (1.0 + dt * k / hs**1.5)
    return jnp.where(h1 > H_DRY, u1, 0.0)


def step(y, dt, t0, args: OpenChuteArgs, outlet: str):
    """One IMEX step of length dt from y = (h (N,), q (N,), out (1,)) at t0: explicit HLL
    fluxes, exact friction at theta(t0 + dt); ``out`` accumulates the mass that left through
    the outlet [d^2]. Returns (y1, Courant number max(|u| + sqrt(h cos theta)) dt / dx)."""
    h, q, out = y
    theta1 = args.theta(t0 + dt)
    fh, fq = fluxes(h, q, args.theta(t0), outlet)
    h1 = jnp.maximum(h - dt / args.dx * (fh[1:] - fh[:-1]), 0.0)
    q_star = q - dt / args.dx * (fq[1:] - fq[:-1])
    wet = h1 > H_DRY
    v = jnp.where(wet, q_star / jnp.where(wet, h1, 1.0), 0.0) + dt * jnp.sin(theta1)
    u1 = _friction_step(h1, v, dt, theta1, args)
    courant = jnp.max(jnp.abs(velocity(h, q)) + _sqrt0(jnp.cos(args.theta(t0)) * h)) * dt / args.dx
    return (h1, h1 * u1, out + dt * fh[-1:]), courant


def _branch_change(y0, y1):
    """Cells (N,) that start or stop in the step y0 -> y1, or whose neighbour does."""
    m0, m1 = y0[1] != 0, y1[1] != 0
    c = m0 != m1
    c = c | jnp.concatenate([c[1:], c[-1:]]) | jnp.concatenate([c[:1], c[:-1]])
    return c


class LocalQuadraticInterpolation(dfx.AbstractLocalInterpolation):
    """Dense output of one step of :class:`OpenChuteEuler`: the quadratic through the previous
    accepted step's start, y0 and y1 (Newton form y0 + a1 (t - t0) + c (t - t0)(t - t1), with
    a1 = (y1 - y0) / dt the step's chord, a0 the previous step's and c = (a1 - a0) / (dt + dt0);
    linear for the first step of a solve, dt0 = 0). Its slope is continuous across steps to
    O(dt^2), where the linear interpolant's jumps by (a1 - a0) at every step: an event's
    reverse-mode time derivative -(dg/dp) / (dg/dt) then follows the step-to-step trend instead of
    a saw-tooth of period one step (about 0.2 % of d theta_start, which the near cancellation in
    d h_stop amplified to 12 %)."""

    t0: Any
    t1: Any
    y0: Any
    y1: Any
    a0: Any
    dt0: Any

    def evaluate(self, t0, t1=None, left=True):
        del left
        if t1 is not None:
            return jax.tree_util.tree_map(lambda a, b: b - a, self.evaluate(t0), self.evaluate(t1))
        dt = self.t1 - self.t0
        has = self.dt0 > 0
        den = jnp.where(has, dt + self.dt0, 1.0)

        def one(y0, y1, a0):
            a1 = (y1 - y0) / dt
            c = jnp.where(has, (a1 - a0) / den, 0.0)
            return y0 + a1 * (t0 - self.t0) + c * (t0 - self.t0) * (t0 - self.t1)

        return jax.tree_util.tree_map(one, self.y0, self.y1, self.a0)


class OpenChuteEuler(AbstractFirstOrderStep):
    """IMEX Euler for the open chute: explicit fluxes, exact Coulomb friction (order 1, error
    order 2). The error estimate is 0.5 dt (a1 - a0) with a = dy/dt over the current and the
    previous accepted step (first-same-as-last, as ``ViscoplasticEuler``); a step over the
    Courant limit 0.9 returns an infinite error and is rejected. With the Pouliquen-Forterre law
    the estimate is left out (set to 0) in the cells that start or stop in the step and their
    neighbours: the acceleration jumps there (static to dynamic friction), which is no
    truncation error of the smooth dynamics, and controlling it would shrink the step to nothing
    at every arrest (measured: 3 of 4 steps rejected, the deposit never completed)."""

    outlet: str = eqx.field(static=True, default="free")

    interpolation_cls: ClassVar[Callable[..., LocalQuadraticInterpolation]] = LocalQuadraticInterpolation

    def init(self, terms, t0, t1, y0, args):
        return jax.tree_util.tree_map(jnp.zeros_like, y0), jnp.zeros_like(jnp.asarray(t0, dtype=float))

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        dt = t1 - t0
        a0, dt0 = solver_state
        y1, courant = step(y0, dt, t0, args, self.outlet)
        a1 = jax.tree_util.tree_map(lambda a, b: (b - a) / dt, y0, y1)
        bad = courant > 0.9
        err = jax.tree_util.tree_map(lambda n, o: 0.5 * dt * (n - o), a1, a0)
        if args.pf is not None:  # set-valued friction: no error estimate across a change of branch
            near = _branch_change(y0, y1)
            err = (jnp.where(near, 0.0, err[0]), jnp.where(near, 0.0, err[1]), err[2])
        y_error = jax.tree_util.tree_map(lambda e: jnp.where(bad, jnp.inf, e), err)
        return y1, y_error, dict(y0=y0, y1=y1, a0=a0, dt0=dt0), (a1, dt), dfx.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def vector_field(outlet: str):
    """The ODE term's dy/dt, as the limit of a short :func:`step` (the solver itself never calls it)."""

    def vf(t, y, args):
        dt = 1e-6 * jnp.ones_like(t)
        y1, _ = step(y, dt, t, args, outlet)
        return jax.tree_util.tree_map(lambda a, b: (b - a) / dt, y, y1)

    return vf
