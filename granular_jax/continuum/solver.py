"""diffrax solvers for the layer: the exact implicit step of ``model`` (mu(I): ``ViscoplasticEuler``;
nonlocal granular fluidity: ``NonlocalEuler``, velocity and fluidity stepped together).

diffrax still does the stepping (adaptive, PID control), the threshold event with root
finding, saving and the adjoint; this solver only supplies the step. The error estimate is
the trapezoidal one of diffrax's ImplicitEuler, 0.5 dt (a1 - a0), with a = du/dt over the
current and the previous accepted step (first-same-as-last in the solver state).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from .model import ChuteArgs, NonlocalArgs, _interleave, implicit_step, nonlocal_step, static_stress


ARREST_FLOOR = 1e-10
"""|u| [units of sqrt(g d)] below which the exact solver's velocity is at rest: round-off
leaves about 1e-20 in a layer at rest, so arrest is |u_top| <= ARREST_FLOOR (about 1e-11 m/s)."""


class AbstractFirstOrderStep(dfx.AbstractAdaptiveSolver):
    """What the package's one-step solvers (:class:`ViscoplasticEuler`, :class:`NonlocalEuler`,
    :class:`granular_jax.continuum.saint_venant.OpenChuteEuler`) share: any term, linear dense
    output, order 1 with an error estimate of order 2."""

    term_structure: ClassVar = dfx.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., dfx.LocalLinearInterpolation]] = dfx.LocalLinearInterpolation

    def order(self, terms):
        return 1

    def error_order(self, terms):
        return 2


class ViscoplasticEuler(AbstractFirstOrderStep):
    """Backward Euler, exact for the set-valued yield stress (order 1, error order 2).

    The state y is the node velocity u, shape (n,); ``args`` is a :class:`ChuteArgs`.
    The solver state is (tau, a): the face stresses of the last step (Newton's starting
    guess) and the last acceleration. A step whose Newton iteration fails to converge
    returns an infinite error, so the step-size controller rejects it and retries smaller.
    The initial state must be at equilibrium (rest or steady flow), as both protocols are.

    Arrest inside a step: the exact step brings the surface to exactly u = 0 at the end of
    the step in which it arrests (to round-off, see ARREST_FLOOR), wherever inside the step the arrest happened. With
    ``extrapolate_arrest`` the dense output of that step (which diffrax's event root find
    uses) follows the surface's last deceleration, u0 + a0 (t - t0), so the arrest time is
    located inside the step, t0 + u0 / |a0|, and depends smoothly on the parameters (a
    plain linear interpolant would pin it to the step end, with zero gradient). Only the
    surface node's dense output in an arrest step changes; the solution itself does not.
    """

    extrapolate_arrest: bool = eqx.field(static=True, default=True)

    def init(self, terms, t0, t1, y0, args: ChuteArgs):
        return static_stress(args.protocol.theta(t0), args, y0.shape[-1]), jnp.zeros_like(y0)

    def step(self, terms, t0, t1, y0, args: ChuteArgs, solver_state, made_jump):
        tau0, a0 = solver_state
        dt = t1 - t0
        y1, tau1, ok = implicit_step(y0, tau0, dt, args.protocol.theta(t1), args)
        a1 = (y1 - y0) / dt
        y_error = jnp.where(ok, 0.5 * dt * (a1 - a0), jnp.inf)
        y1_dense = y1
        if self.extrapolate_arrest:
            u_free = y0[-1] + a0[-1] * dt  # the surface, had it kept its last deceleration
            arrested = (jnp.abs(y1[-1]) <= ARREST_FLOOR) & (jnp.abs(y0[-1]) > ARREST_FLOOR)
            arrested = arrested & (jnp.sign(u_free) == -jnp.sign(y0[-1]))
            y1_dense = y1.at[-1].set(jnp.where(arrested, u_free, y1[-1]))
        dense_info = dict(y0=y0, y1=y1_dense)
        return y1, y_error, dense_info, (tau1, a1), dfx.RESULTS.successful

    def func(self, terms, t0, y0, args: ChuteArgs):
        return terms.vf(t0, y0, args)


def acceleration(t, u, args: ChuteArgs):
    """du/dt of the layer at (t, u), as the limit of a very short exact implicit step.

    The vector field of the ``diffrax.ODETerm`` that :class:`ViscoplasticEuler` integrates
    (the solver itself never calls it: it takes whole implicit steps).
    """
    dt = 1e-6 * jnp.ones_like(t)
    theta = args.protocol.theta
    u1, _, _ = implicit_step(u, static_stress(theta(t), args, u.shape[-1]), dt, theta(t + dt), args)
    return (u1 - u) / dt


class NonlocalEuler(AbstractFirstOrderStep):
    """Backward Euler for the NGF layer (order 1, error order 2): y = (u (n,), g (n,)).

    Each step is :func:`~granular_jax.continuum.model.nonlocal_step` (u and g together, block-
    tridiagonal Newton). The solver state is (x, a): the interleaved (tau, g) of the last step and
    the last acceleration and fluidity rate. The error estimate is the trapezoidal one of
    :class:`ViscoplasticEuler` for u and for g (for g only where t0 > 0: with t0 = 0 g is slaved to
    the stress, not a state), and :func:`state_error_norm` takes the larger of their RMS norms, so
    with A = 0 and t0 = 0 the steps are exactly those of the local model. g's error is relative to
    g (fields ``rtol``, ``atol``: the step controller's): while a seed grows by many decades u is
    nearly zero and says nothing about the step, and an absolute tolerance on g left theta_start
    0.14 deg early at 10 deg/s (h = 20 d). A failed Newton gives an
    infinite error (the controller retries smaller). The arrest-step dense output is that of :class:`ViscoplasticEuler`
    (it only acts where u_top reaches exactly zero, which the NGF layer does only with A = t0 = 0).
    """

    rtol: float = eqx.field(static=True, default=1e-5)
    atol: float = eqx.field(static=True, default=1e-7)

    def init(self, terms, t0, t1, y0, args: NonlocalArgs):
        u0, g0 = y0
        x0 = _interleave(static_stress(args.protocol.theta(t0), args, u0.shape[-1]), g0)
        return x0, jnp.zeros_like(u0), jnp.zeros_like(g0)

    def step(self, terms, t0, t1, y0, args: NonlocalArgs, solver_state, made_jump):
        x0, a0, b0 = solver_state
        u0, g0 = y0
        dt = t1 - t0
        u1, g1, x1, ok = nonlocal_step(u0, g0, x0, dt, args.protocol.theta(t1), args)
        a1, b1 = (u1 - u0) / dt, (g1 - g0) / dt
        u_error = jnp.where(ok, 0.5 * dt * (a1 - a0), jnp.inf)
        # g relative to itself (the controller's atol would leave a seed's growth over many decades
        # uncontrolled): the reported error is rescaled so that the controller's scaled error is
        # |e_g| / (rtol (|g| + g_min)); ``rtol``/``atol`` must be the controller's.
        rel = (self.atol + self.rtol * jnp.maximum(jnp.abs(g0), jnp.abs(g1))) / (self.rtol * (jnp.abs(g1) + args.g_min))
        g_error = jnp.where(args.T0 > 0, 0.5 * dt * (b1 - b0) * rel, 0.0)
        u_free = u0[-1] + a0[-1] * dt
        arrested = (jnp.abs(u1[-1]) <= ARREST_FLOOR) & (jnp.abs(u0[-1]) > ARREST_FLOOR)
        arrested = arrested & (jnp.sign(u_free) == -jnp.sign(u0[-1]))
        u1_dense = u1.at[-1].set(jnp.where(arrested, u_free, u1[-1]))
        dense_info = dict(y0=y0, y1=(u1_dense, g1))
        return (u1, g1), (u_error, g_error), dense_info, (x1, a1, b1), dfx.RESULTS.successful

    def func(self, terms, t0, y0, args: NonlocalArgs):
        return terms.vf(t0, y0, args)


def state_error_norm(error):
    """The step controller's norm for :class:`NonlocalEuler`: the larger RMS of the scaled u and g errors."""
    return jnp.maximum(optx.rms_norm(error[0]), optx.rms_norm(error[1]))


def nonlocal_rate(t, y, args: NonlocalArgs):
    """(du/dt, dg/dt) of the NGF layer at (t, y), as the limit of a very short implicit step (the
    vector field of the ``diffrax.ODETerm``; :class:`NonlocalEuler` itself takes whole steps)."""
    u, g = y
    dt = 1e-6 * jnp.ones_like(t)
    theta = args.protocol.theta
    x = _interleave(static_stress(theta(t), args, u.shape[-1]), g)
    u1, g1, _, _ = nonlocal_step(u, g, x, dt, theta(t + dt), args)
    return (u1 - u) / dt, (g1 - g) / dt
