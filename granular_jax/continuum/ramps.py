"""Transient solves of the layer (paper eqs 1-5): start/stop ramps, histories, relaxation.

Each function solves ONE configuration (write the single-sample function, let callers
vmap it): ``threshold_angle`` is what :mod:`granular_jax.sweep` batches. Inputs are SI
(h in m, velocities in m/s, angles via :class:`Protocol`); results are SI and degrees.

Every function takes the local :class:`Rheology` (mu(I), state u) or the nonlocal
:class:`~granular_jax.rheology.Nonlocal` (NGF, state (u, g), :class:`NonlocalEuler`); which one is
decided at trace time by the rheology's type, so each compiles once.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._checks import _traced, check_finite, check_positive, check_range
from ..params import Material, Rheology
from ..protocol import THETA_LIMIT_DEG, Protocol
from ..rheology import Nonlocal, steady_surface_velocity, steady_velocity, theta_stop_qs
from .model import ChuteArgs, NonlocalArgs, node_heights, nonlocal_steady_state, steady_state
from .solver import ARREST_FLOOR, NonlocalEuler, ViscoplasticEuler, acceleration, nonlocal_rate, state_error_norm


class SolverOptions(eqx.Module):
    """Numerical settings (compile-time constants, shared by every member of a batch).

    n_cells: grid cells across the layer (the same for every h, so h vmaps);
    rtol, atol: step-size control on the node velocities (atol in units of sqrt(g d));
    max_steps: step budget per solve; theta_limit_deg: a ramp that has not crossed its
    threshold by this |angle| gives up (reported as not detected). Gradients are reverse mode
    (``diffrax.RecursiveCheckpointAdjoint``: use jax.grad / jax.jacrev); forward mode
    through the adaptive solve was measured to disagree with finite differences and is not
    offered.
    """

    n_cells: int = eqx.field(static=True, default=64)
    rtol: float = eqx.field(static=True, default=1e-5)
    atol: float = eqx.field(static=True, default=1e-7)
    max_steps: int = eqx.field(static=True, default=16384)
    theta_limit_deg: float = eqx.field(static=True, default=THETA_LIMIT_DEG)

    def __check_init__(self):
        if self.n_cells < 2:
            raise ValueError(f"n_cells must be >= 2, got {self.n_cells}")


class RampResult(eqx.Module):
    """theta_deg: measured angle [deg] (NaN where not detected); detected: bool;
    t_s: time of detection since the ramp began [s]; num_steps: accepted steps;
    exhausted: the step budget (``SolverOptions.max_steps``) ran out before the threshold
    or the angle limit was reached (raise max_steps) — as opposed to a threshold that the
    ramp never reaches before ``theta_limit_deg``."""

    theta_deg: jax.Array
    detected: jax.Array
    t_s: jax.Array
    num_steps: jax.Array
    exhausted: jax.Array


def chute_args(h, protocol: Protocol, rheology: Rheology, material: Material) -> ChuteArgs:
    """Dimensionless :class:`ChuteArgs` from SI inputs, checked: concrete bad values raise
    ``ValueError``; traced ones (inside jit/vmap/grad) carry a run-time check with the same
    message (:mod:`granular_jax._checks`), so the solve fails naming the parameter."""
    h = check_positive("h", h, "m")
    if not _traced(rheology) and not _traced(material):
        # concrete: the documented physical ranges (params.RANGES) before any solve
        rheology.validate() if isinstance(rheology, Nonlocal) else Rheology(rheology.mu_s, rheology.beta).validate()
        material.validate()
    # traced (fits' trial steps, vmapped batches): the run-time checks of the solver's domain
    mu_s = check_positive("mu_s", rheology.mu_s)
    beta = check_positive("beta", rheology.beta)
    phi = check_range("phi", material.phi, 0.0, 1.0)
    d = check_positive("d", material.d, "m")
    protocol = eqx.tree_at(lambda p: p.theta_dot, protocol, check_finite("theta_dot", protocol.theta_dot))
    base = ChuteArgs(
        H=jnp.asarray(h / d, dtype=float),
        mu_s=jnp.asarray(mu_s, dtype=float),
        beta=jnp.asarray(beta, dtype=float),
        phi=jnp.asarray(phi, dtype=float),
        protocol=jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=float),
                                        protocol.in_time_unit(material.time_scale)),
    )
    if not isinstance(rheology, Nonlocal):
        return base
    r = rheology.validate()
    ts = material.time_scale
    return NonlocalArgs(base.H, base.mu_s, base.beta, base.phi, base.protocol,
                        A=jnp.asarray(r.A, dtype=float), T0=jnp.asarray(r.t0 / ts, dtype=float),
                        g_min=jnp.asarray(r.g_min * ts, dtype=float))


def initial_velocity(args: ChuteArgs, protocol: Protocol, n: int):
    """Start: rest. Stop: the exact discrete steady state at theta0 (eq 6 on the grid).

    NGF (``NonlocalArgs``): the state (u, g); start: rest at the fluidity floor g = g_min (the seed
    of the flow, see :class:`~granular_jax.rheology.Nonlocal`); stop: the discrete steady NGF flow
    at theta0 (:func:`~granular_jax.continuum.model.nonlocal_steady_state`)."""
    if isinstance(args, NonlocalArgs):
        u_steady, g_steady, _ = nonlocal_steady_state(args.theta0, args, n)
        stop = protocol.is_stop > 0.5
        return (jnp.where(stop, u_steady, jnp.zeros_like(u_steady)),
                jnp.where(stop, g_steady, jnp.full_like(g_steady, args.g_min)))
    u_steady, _ = steady_state(args.theta0, args, n)
    return jnp.where(protocol.is_stop > 0.5, u_steady, jnp.zeros_like(u_steady))


def _u(y):
    """The node velocities of a state (u, or (u, g) for the NGF layer)."""
    return y[0] if isinstance(y, tuple) else y


def _ramp_steps(args: ChuteArgs):
    """(first step, largest step) of a ramp: 0.01 deg and 0.5 deg of inclination."""
    rate = jnp.abs(args.theta_dot)
    return jnp.deg2rad(0.01) / rate, jnp.deg2rad(0.5) / rate


def _solve(args, u0, t1, dt0, options, saveat, event=None, dtmax=None):
    if isinstance(args, NonlocalArgs):
        return dfx.diffeqsolve(
            dfx.ODETerm(nonlocal_rate), NonlocalEuler(options.rtol, options.atol), t0=jnp.zeros_like(t1), t1=t1,
            dt0=dt0, y0=u0, args=args, saveat=saveat,
            stepsize_controller=dfx.PIDController(rtol=options.rtol, atol=options.atol, dtmax=dtmax,
                                                  norm=state_error_norm),
            event=event, max_steps=options.max_steps, adjoint=dfx.RecursiveCheckpointAdjoint(), throw=False,
        )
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

    With the NGF rheology (:class:`~granular_jax.rheology.Nonlocal`) arrest is asymptotic (below
    h_stop the fluidity decays exponentially), so a stop ramp needs u_stop > 0 (e.g. the DEM's
    7e-4 m/s): u_stop = 0 raises ``ValueError`` (concrete) or a run-time error (traced).
    """
    n = options.n_cells
    args = chute_args(h, protocol, rheology, material)
    u_scale = material.velocity_scale
    if isinstance(args, NonlocalArgs):
        protocol = _check_nonlocal_stop(protocol)
    # Arrest (u_stop = 0) is |u_top| <= ARREST_FLOOR: round-off, not a physical threshold.
    floor = ARREST_FLOOR * u_scale
    u_detect = jnp.where(protocol.is_stop > 0.5, jnp.maximum(protocol.u_threshold, floor), protocol.u_threshold)
    detect = eqx.tree_at(lambda p: p.u_threshold, protocol, u_detect)

    def cond_fn(t, y, args, **kwargs):
        return detect.crossing(_u(y)[-1] * u_scale)

    event = dfx.Event(cond_fn, root_finder=optx.Bisection(rtol=1e-12, atol=1e-12))
    t1 = args.protocol.limit_time(options.theta_limit_deg)
    dt0, dtmax = _ramp_steps(args)
    sol = _solve(args, initial_velocity(args, protocol, n), t1, dt0, options, dfx.SaveAt(t1=True), event, dtmax)
    detected = sol.result == dfx.RESULTS.event_occurred
    t_event = sol.ts[-1]
    theta = jnp.rad2deg(args.protocol.theta(t_event))
    return RampResult(
        theta_deg=jnp.where(detected, theta, jnp.nan),
        detected=detected,
        t_s=t_event * material.time_scale,
        num_steps=sol.stats["num_accepted_steps"],
        exhausted=sol.result == dfx.RESULTS.max_steps_reached,
    )


_NONLOCAL_STOP = ("u_stop must be > 0 m/s with the nonlocal rheology (arrest is asymptotic: the fluidity decays "
                  "exponentially and u_top never reaches 0; the DEM uses 7e-4 m/s)")


def _check_nonlocal_stop(protocol: Protocol) -> Protocol:
    bad = lambda p: (p.is_stop > 0.5) & (p.u_threshold <= 0)  # noqa: E731
    leaves = (protocol.is_stop, protocol.u_threshold)
    if not any(isinstance(v, jax.core.Tracer) for v in leaves):
        if np.any(np.asarray(bad(jax.tree_util.tree_map(np.asarray, protocol)))):
            raise ValueError(_NONLOCAL_STOP)
        return protocol
    u = eqx.error_if(protocol.u_threshold, bad(protocol), _NONLOCAL_STOP)
    return eqx.tree_at(lambda p: p.u_threshold, protocol, u)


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
    t_end = float(args.protocol.time_at(np.deg2rad(theta_end_deg)))
    if t_end <= 0:
        raise ValueError(f"theta_end must lie beyond theta0 in the ramp direction, got {theta_end_deg:g} deg")
    ts = np.linspace(0.0, t_end, num_saves)
    t_prof = t_end  # always one extra save, so every history has the same shape (one compile)
    if profile_at_deg is not None:
        tp = float(args.protocol.time_at(np.deg2rad(profile_at_deg)))
        t_prof = tp if 0 < tp < t_end else t_end
    ts = np.sort(np.append(ts, t_prof))
    sol = _history_solve(args, initial_velocity(args, protocol, n), jnp.asarray(ts), options)
    if sol.result != dfx.RESULTS.successful:
        raise RuntimeError(f"continuum history did not finish: {sol.result}")
    ys = np.asarray(_u(sol.ys)) * float(material.velocity_scale)
    out = dict(
        t_s=ts * float(material.time_scale),
        theta_deg=np.rad2deg(np.asarray(args.protocol.theta(jnp.asarray(ts)))),
        u_top_m_s=ys[:, -1],
    )
    if profile_at_deg is not None and t_prof < t_end:
        i = int(np.argmin(np.abs(ts - t_prof)))
        out["z_m"] = np.concatenate([[0.0], np.asarray(node_heights(args.H, n))]) * float(material.d)
        out["u_profile_m_s"] = np.concatenate([[0.0], ys[i]])
    return out


def surface_velocity(
    ts,
    h,
    protocol: Protocol,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
):
    """u_top(t) [m/s] of a ramp without threshold at times ts [s] (sorted, >= 0), shape of ts.

    Start ramps begin at rest, stop ramps from the discrete eq 6 steady state at theta0.
    Pure and differentiable in h, rheology and material (reverse mode); vmappable.
    """
    n = options.n_cells
    args = chute_args(h, protocol, rheology, material)
    t = jnp.asarray(ts, dtype=float) / material.time_scale
    dt0, dtmax = _ramp_steps(args)
    sol = _solve(args, initial_velocity(args, protocol, n), t[-1], dt0, options, dfx.SaveAt(ts=t), dtmax=dtmax)
    return _u(sol.ys)[:, -1] * material.velocity_scale


@eqx.filter_jit
def _history_solve(args, u0, ts, options):
    dt0, dtmax = _ramp_steps(args)
    return _solve(args, u0, ts[-1], dt0, options, dfx.SaveAt(ts=ts), dtmax=dtmax)


def relax(
    h,
    theta_deg,
    duration_s,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    u0=None,
    g0=None,
):
    """Hold the slope at theta_deg for duration_s from rest (or from u0 [m/s], shape (n,); NGF:
    from the fluidity g0 [1/s], shape (n,), default the floor g_min).

    Returns (z [m] (n,), u [m/s] (n,)) at the end: the transient approach to eq 6.
    """
    n = options.n_cells
    args = chute_args(h, Protocol.constant(theta_deg), rheology, material)
    t1 = jnp.asarray(duration_s / material.time_scale, dtype=float)
    y0 = jnp.zeros(n) if u0 is None else jnp.asarray(u0) / material.velocity_scale
    if isinstance(args, NonlocalArgs):
        y0 = (y0, jnp.full((n,), args.g_min) if g0 is None else jnp.asarray(g0) * material.time_scale)
    sol = _solve(args, y0, t1, 1e-3 * t1, options, dfx.SaveAt(t1=True))
    return node_heights(args.H, n) * material.d, _u(sol.ys)[-1] * material.velocity_scale


def flow_development(
    h,
    rates_deg_s,
    rheology: Rheology = Rheology(),
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    start_end_deg: float = 25.0,
    stop_end_deg: float = -15.0,
    profile_at_deg: float = 20.0,
    num_saves: int = 400,
):
    """The data of the paper's Fig. 2: start and stop ramps without a threshold.

    Returns (histories, qs): histories[(protocol, rate)] is a :func:`history` dict (plus
    ``t_qs_s``, the time at which the start ramp passes arctan mu_s); qs holds eq 6 at the
    surface against theta and the eq 6 profile at profile_at_deg. The stop ramp ends at
    stop_end_deg (default -15 deg, just above -arctan mu_s, where a layer at rest would
    start to slide upslope).
    """
    histories = {}
    for rate in rates_deg_s:
        for prot, end in (("start", start_end_deg), ("stop", stop_end_deg)):
            p = Protocol.make(prot, rate)
            hist = history(h, p, end, rheology, material, options, num_saves, profile_at_deg)
            hist["t_qs_s"] = float(p.time_at(theta_stop_qs(rheology)))
            histories[(prot, float(rate))] = hist
    theta = np.linspace(stop_end_deg, start_end_deg, 500)
    z = np.linspace(0.0, float(h), 200)
    qs = dict(
        theta_deg=theta,
        u_top_m_s=np.asarray(steady_surface_velocity(np.deg2rad(theta), h, rheology, material)),
        z_m=z,
        u_profile_m_s=np.asarray(steady_velocity(z, np.deg2rad(profile_at_deg), h, rheology, material)),
        d_m=float(material.d),
        h_over_d=float(h / material.d),
    )
    return histories, qs


def history_tables(histories: dict, material: Material, profile_deg: float) -> tuple[list[dict], list[dict]]:
    """The rows of history.csv and profiles.csv from :func:`flow_development`'s histories:
    (protocol, rate_deg_s, t_s [s], theta_deg [deg], u_top_m_s [m/s]) per saved time, and
    (protocol, rate_deg_s, theta_deg = profile_deg, z_over_d, u_m_s [m/s]) per node of the u(z)
    snapshot."""
    rows, prof = [], []
    for (prot, rate), hist in histories.items():
        for t, th, u in zip(hist["t_s"], hist["theta_deg"], hist["u_top_m_s"]):
            rows.append(dict(protocol=prot, rate_deg_s=rate, t_s=t, theta_deg=th, u_top_m_s=u))
        for z, u in zip(hist.get("z_m", []), hist.get("u_profile_m_s", [])):
            prof.append(dict(protocol=prot, rate_deg_s=rate, theta_deg=profile_deg, z_over_d=z / material.d, u_m_s=u))
    return rows, prof


def steady_start_angle(h, u_t, rheology: Nonlocal = Nonlocal(), material: Material = Material(),
                       options: SolverOptions = SolverOptions()):
    """The NGF quasi-static starting angle [deg]: where the steady NGF flow's u_top reaches u_t [m/s]
    (the nonlocal counterpart of eq 7, on the solver's grid). h [m].

    u_top of the steady branch (:func:`~granular_jax.continuum.model.nonlocal_steady_state`) grows
    from 0 at the angle where h = h_stop; the root of log u_top(theta) = log u_t above that angle is
    found by bisection in x = log(tan theta - tan theta*), differentiable by the implicit function
    theorem (optimistix).
    """
    u_t = check_positive("u_t", u_t, "m/s")
    n = options.n_cells
    rheology = rheology.validate()
    args0 = chute_args(h, Protocol.constant(0.0), rheology, material)
    tan_star = args0.mu_s + (0.5 * jnp.pi * args0.A / args0.H) ** 2 * (1.0 + 1e-9)

    def u_top(log_x):
        u, _, _ = nonlocal_steady_state(jnp.arctan(tan_star + jnp.exp(log_x)), args0, n)
        return u[-1] * material.velocity_scale

    def residual(log_x, _):
        return jnp.log(jnp.maximum(u_top(log_x), 1e-300)) - jnp.log(u_t)

    zero = jnp.zeros((), dtype=float)
    sol = optx.root_find(residual, optx.Bisection(rtol=1e-10, atol=1e-10), zero, options=dict(
        lower=zero - 30.0, upper=zero + 1.5), max_steps=200, throw=False)
    return jnp.rad2deg(jnp.arctan(tan_star + jnp.exp(sol.value)))
