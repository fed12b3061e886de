"""Transient solves of the layer (paper eqs 1-5): start/stop ramps, histories, relaxation.

Each function solves ONE configuration (write the single-sample function, let callers
vmap it): ``threshold_angle`` is what :mod:`granular_jax.sweep` batches. Inputs are SI
(h in m, velocities in m/s, angles via :class:`Protocol`); results are SI and degrees.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..params import Material, Rheology
from ..protocol import Protocol
from .model import ChuteArgs, node_heights, steady_state
from .solver import ARREST_FLOOR, ViscoplasticEuler, acceleration


class SolverOptions(eqx.Module):
    """Numerical settings (compile-time constants, shared by every member of a batch).

    n_cells: grid cells across the layer (the same for every h, so h vmaps);
    rtol, atol: step-size control on the node velocities (atol in units of sqrt(g d));
    max_steps: step budget per solve; theta_limit_deg: a ramp that has not crossed its
    threshold by this |angle| gives up (reported as not detected).
    """

    n_cells: int = eqx.field(static=True, default=64)
    rtol: float = eqx.field(static=True, default=1e-5)
    atol: float = eqx.field(static=True, default=1e-7)
    max_steps: int = eqx.field(static=True, default=16384)
    theta_limit_deg: float = eqx.field(static=True, default=80.0)


class RampResult(eqx.Module):
    """theta_deg: measured angle [deg] (NaN where not detected); detected: bool;
    t_s: time of detection since the ramp began [s]; num_steps: accepted steps."""

    theta_deg: jax.Array
    detected: jax.Array
    t_s: jax.Array
    num_steps: jax.Array


def chute_args(h, protocol: Protocol, rheology: Rheology, material: Material) -> ChuteArgs:
    """Dimensionless :class:`ChuteArgs` from SI inputs."""
    return ChuteArgs(
        H=jnp.asarray(h / material.d, dtype=float),
        mu_s=jnp.asarray(rheology.mu_s, dtype=float),
        beta=jnp.asarray(rheology.beta, dtype=float),
        phi=jnp.asarray(material.phi, dtype=float),
        theta0=jnp.asarray(protocol.theta0, dtype=float),
        theta_dot=jnp.asarray(protocol.theta_dot * material.time_scale, dtype=float),
    )


def initial_velocity(args: ChuteArgs, protocol: Protocol, n: int):
    """Start: rest. Stop: the exact discrete steady state at theta0 (eq 6 on the grid)."""
    u_steady, _ = steady_state(args.theta0, args, n)
    return jnp.where(protocol.is_stop > 0.5, u_steady, jnp.zeros_like(u_steady))


def _ramp_span(args: ChuteArgs, protocol: Protocol, options: SolverOptions):
    limit = jnp.where(protocol.is_stop > 0.5, -1.0, 1.0) * jnp.deg2rad(options.theta_limit_deg)
    t1 = (limit - args.theta0) / args.theta_dot
    dtheta = jnp.deg2rad(0.01) / jnp.abs(args.theta_dot)
    return t1, dtheta


def _solve(args, u0, t1, dt0, options, saveat, event=None, dtmax=None):
    return dfx.diffeqsolve(
        dfx.ODETerm(acceleration),
        ViscoplasticEuler(),
        t0=jnp.zeros_like(t1),
        t1=t1,
        dt0=dt0,
        y0=u0,
        args=args,
        saveat=saveat,
        stepsize_controller=dfx.PIDController(rtol=options.rtol, atol=options.atol, dtmax=dtmax),
        event=event,
        max_steps=options.max_steps,
        adjoint=dfx.RecursiveCheckpointAdjoint(),
        throw=False,
    )


def threshold_angle(
    h,
    protocol: Protocol,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
) -> RampResult:
    """theta_start or theta_stop of one layer (paper Fig. 1 protocol, eqs 1-5).

    h: layer thickness [m]; ``protocol`` says start or stop, the rate and the threshold.
    The angle is where the real-valued detection function ``protocol.crossing(u_top)``
    changes sign, located by a diffrax event with a Newton root find on the dense output,
    so it is differentiable with respect to h, the rheology and the material.
    """
    n = options.n_cells
    args = chute_args(h, protocol, rheology, material)
    u_scale = material.velocity_scale
    # Arrest (u_stop = 0) is |u_top| <= ARREST_FLOOR: round-off, not a physical threshold.
    floor = ARREST_FLOOR * u_scale
    detect = eqx.tree_at(lambda p: p.u_threshold, protocol,
                         jnp.where(protocol.is_stop > 0.5, jnp.maximum(protocol.u_threshold, floor), protocol.u_threshold))

    def cond_fn(t, y, args, **kwargs):
        return detect.crossing(y[-1] * u_scale)

    event = dfx.Event(cond_fn, root_finder=optx.Bisection(rtol=1e-12, atol=1e-12))
    t1, dt0 = _ramp_span(args, protocol, options)
    sol = _solve(args, initial_velocity(args, protocol, n), t1, dt0, options, dfx.SaveAt(t1=True), event,
                 dtmax=jnp.deg2rad(0.5) / jnp.abs(args.theta_dot))
    detected = sol.result == dfx.RESULTS.event_occurred
    t_event = sol.ts[-1]
    theta = jnp.rad2deg(args.theta(t_event))
    return RampResult(
        theta_deg=jnp.where(detected, theta, jnp.nan),
        detected=detected,
        t_s=t_event * material.time_scale,
        num_steps=sol.stats["num_accepted_steps"],
    )


def history(
    h,
    protocol: Protocol,
    theta_end_deg: float,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    num_saves: int = 400,
    profile_at_deg: float | None = 20.0,
):
    """Time history of a ramp without a threshold (paper Fig. 2).

    Ramps from protocol.theta0 to theta_end_deg. Returns a dict of numpy arrays:
    ``t_s`` (num_saves,), ``theta_deg``, ``u_top_m_s``, and, when profile_at_deg lies on the
    ramp, ``z_m`` (n+1,) and ``u_profile_m_s`` (n+1,): u(z) when theta passes profile_at_deg.
    """
    n = options.n_cells
    args = chute_args(h, protocol, rheology, material)
    t_end = float((np.deg2rad(theta_end_deg) - float(args.theta0)) / float(args.theta_dot))
    if t_end <= 0:
        raise ValueError(f"theta_end must lie beyond theta0 in the ramp direction, got {theta_end_deg:g} deg")
    ts = np.linspace(0.0, t_end, num_saves)
    t_prof = None
    if profile_at_deg is not None:
        t_prof = (np.deg2rad(profile_at_deg) - float(args.theta0)) / float(args.theta_dot)
        if 0 < t_prof < t_end:
            ts = np.unique(np.append(ts, t_prof))
        else:
            t_prof = None
    _, dt0 = _ramp_span(args, protocol, options)
    sol = jax.jit(lambda a, u0: _solve(a, u0, jnp.asarray(t_end), dt0, options, dfx.SaveAt(ts=jnp.asarray(ts)),
                                       dtmax=jnp.deg2rad(0.5) / jnp.abs(a.theta_dot)))(
        args, initial_velocity(args, protocol, n)
    )
    if sol.result != dfx.RESULTS.successful:
        raise RuntimeError(f"continuum history did not finish: {sol.result}")
    ys = np.asarray(sol.ys) * float(material.velocity_scale)
    out = dict(
        t_s=ts * float(material.time_scale),
        theta_deg=np.rad2deg(float(args.theta0) + float(args.theta_dot) * ts),
        u_top_m_s=ys[:, -1],
    )
    if t_prof is not None:
        i = int(np.argmin(np.abs(ts - t_prof)))
        out["z_m"] = np.concatenate([[0.0], np.asarray(node_heights(args.H, n))]) * float(material.d)
        out["u_profile_m_s"] = np.concatenate([[0.0], ys[i]])
    return out


def relax(
    h,
    theta_deg,
    duration_s,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    u0=None,
):
    """Hold the slope at theta_deg for duration_s from rest (or from u0 [m/s], shape (n,)).

    Returns (z [m] (n,), u [m/s] (n,)) at the end: the transient approach to eq 6.
    """
    n = options.n_cells
    prot = Protocol(theta0=jnp.deg2rad(theta_deg), theta_dot=jnp.asarray(0.0), u_threshold=jnp.asarray(0.0),
                    is_stop=jnp.asarray(0.0))
    args = chute_args(h, prot, rheology, material)
    t1 = jnp.asarray(duration_s / material.time_scale, dtype=float)
    y0 = jnp.zeros(n) if u0 is None else jnp.asarray(u0) / material.velocity_scale
    sol = _solve(args, y0, t1, 1e-3 * t1, options, dfx.SaveAt(t1=True))
    return node_heights(args.H, n) * material.d, sol.ys[-1] * material.velocity_scale
