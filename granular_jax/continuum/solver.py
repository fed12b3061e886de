"""A diffrax solver for the viscoplastic layer: the exact implicit step of ``model``.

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

from .model import ChuteArgs, implicit_step, static_stress


ARREST_FLOOR = 1e-10
"""|u| [units of sqrt(g d)] below which the exact solver's velocity is at rest: round-off
leaves about 1e-20 in a layer at rest, so arrest is |u_top| <= ARREST_FLOOR (about 1e-11 m/s)."""


class ViscoplasticEuler(dfx.AbstractAdaptiveSolver):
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

    term_structure: ClassVar = dfx.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., dfx.LocalLinearInterpolation]] = dfx.LocalLinearInterpolation

    def order(self, terms):
        return 1

    def error_order(self, terms):
        return 2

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
