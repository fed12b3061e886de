"""The laboratory protocol (paper Section III, Figs 5-6): an open chute of finite length that erodes.

The chute is the depth-averaged model of :mod:`granular_jax.continuum.saint_venant`
(:class:`~granular_jax.continuum.saint_venant.OpenChuteEuler` on N cells, its outlet one of
:data:`~granular_jax.continuum.saint_venant.OUTLETS`), with the basal friction mu(I) (a
:class:`~granular_jax.params.Rheology`) or the Pouliquen-Forterre law with h_stop(theta) (a
:class:`~granular_jax.rheology.PouliquenForterre`); this module fills it, tilts it, detects
and holds (diffrax events with root finding), and reads the camera.

Protocol (:class:`~granular_jax.protocol.Protocol` with ``hold = 1``): at rest at 14.3 deg, tilt
at theta_dot; detection when the surface velocity averaged over the camera window (centre x_c,
width w) reaches u_t: theta_threshold, t_start; the tilt goes on for the reaction time
(``reaction_s``, default 0), then the angle is held: theta_start, and the camera's velocity then
is the measured u_t; the run ends when that velocity falls below u_stop (0 allowed with the
Pouliquen-Forterre law, whose layers come to rest): t_stop, h_stop = the mean h over the window.
:func:`erosion_repeat` repeats the protocol from each deposit, as the paper's runs do.
"""

from __future__ import annotations

import itertools

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from tqdm.auto import tqdm

from .._checks import _traced, check_choice, check_nonnegative, check_positive, check_range
from ..params import Material, Rheology
from ..protocol import LAB_THETA0_DEG, THETA_LIMIT_DEG, Protocol
from ..rheology import PouliquenForterre, theta_start_qs
from .saint_venant import (
    OUTLETS,
    SURFACE_FACTOR,
    OpenChuteArgs,
    OpenChuteEuler,
    rest_onset_theta,
    PFCell,
    vector_field,
    velocity,
)

DRAINED_FRACTION = 0.25
"""A ramp gives up (not detected) once the window's mean h has fallen below this fraction of
h_start: the drainage wave from the closed upper end has passed the camera, and behind it
the surface velocity only falls (kinematic wave: u_s = 2 x / (3 t) at fixed angle)."""


class ChuteGeometry(eqx.Module):
    """The chute and its camera (compile-time constants; SI lengths).

    length_m: L, from the closed upper end to the open lower end [m]; camera_m: the camera
    window's centre x_c, measured from the upper end [m]; window_m: its width w [m] (the
    velocity is averaged over [x_c - w/2, x_c + w/2], h_stop too); n_cells: N; outlet: one of
    :data:`~granular_jax.continuum.saint_venant.OUTLETS` (free outflow or a lip). Defaults:
    L = 1 m and x_c = 0.5 m (the issue's command; the paper gives no length), w = 0.1 m (our
    choice: a camera field of a few cm to a decimetre), N = 200 (dx = 5 mm = 6.7 d: h_stop
    converged to < 1 %, see tests).
    """

    length_m: float = eqx.field(static=True, default=1.0)
    camera_m: float = eqx.field(static=True, default=0.5)
    window_m: float = eqx.field(static=True, default=0.1)
    n_cells: int = eqx.field(static=True, default=200)
    outlet: str = eqx.field(static=True, default="free")

    def __check_init__(self):
        check_positive("length", self.length_m, "m")
        check_range("camera", self.camera_m, 0.0, self.length_m, f"m (inside the chute of length {self.length_m:g} m)")
        check_range("window", self.window_m, 0.0, 2 * min(self.camera_m, self.length_m - self.camera_m),
                    "m (the window must lie inside the chute)", open_=False)
        check_range("n_cells", self.n_cells, 3, 100001)
        check_choice("outlet", self.outlet, OUTLETS)

    def camera_weights(self) -> np.ndarray:
        """w_i, the fraction of the window covered by cell i (sums to 1); shape (N,), numpy."""
        edges = np.linspace(0.0, self.length_m, self.n_cells + 1)
        lo, hi = self.camera_m - 0.5 * self.window_m, self.camera_m + 0.5 * self.window_m
        if self.window_m == 0.0:
            w = ((edges[:-1] <= lo) & (lo < edges[1:])).astype(float)
        else:
            w = np.clip(np.minimum(edges[1:], hi) - np.maximum(edges[:-1], lo), 0.0, None) / self.window_m
        return w / w.sum()

    def centres_m(self) -> np.ndarray:
        """Cell centres [m], shape (N,)."""
        return (np.arange(self.n_cells) + 0.5) * self.length_m / self.n_cells


class ChuteOptions(eqx.Module):
    """Numerical settings (compile-time constants). cfl: the step's cap, dt <= cfl dx / s_max
    with s_max = 2.5 sqrt(h_start / d) + 2 [sqrt(g d)], an a-priori bound of about twice the
    fastest wave |u| + sqrt(h cos theta) of these runs; a step whose actual Courant number
    max(|u| + sqrt(h cos theta)) dt / dx exceeds 0.9 is rejected and retried smaller. rtol, atol: PID control
    (atol in d and d sqrt(g d)); max_steps: per phase; t_hold_max_s: the longest hold [s]
    after detection (a run that has not stopped by then is reported as not stopped)."""

    cfl: float = eqx.field(static=True, default=0.45)
    rtol: float = eqx.field(static=True, default=1e-3)
    atol: float = eqx.field(static=True, default=1e-5)
    max_steps: int = eqx.field(static=True, default=1 << 18)
    t_hold_max_s: float = eqx.field(static=True, default=600.0)
    theta_limit_deg: float = eqx.field(static=True, default=THETA_LIMIT_DEG)


class ErosionResult(eqx.Module):
    """One run. theta_start_deg [deg] and t_start_s [s] at detection (NaN if none: the angle
    limit, or the window drained first, :data:`DRAINED_FRACTION`); h_stop_over_d (mean h over
    the window at t_stop) and t_stop_s [s, since the ramp began] (NaN if the hold ran out,
    ``ChuteOptions.t_hold_max_s``); detected, stopped: bool; mass_in_over_d2: the initial mass
    h_start L / d^2; mass_out_over_d2: the outlet flux integrated over the run (its own state
    variable); mass_left_over_d2: what is on the chute at the end (all per unit width, in d^2);
    num_steps; exhausted: a phase ran out of steps. The lab's reading: theta_start_deg is the angle
    the ramp was held at, theta_threshold_deg the angle at which the camera crossed u_t (the same
    with no reaction time), t_hold_s when the tilt stopped, u_t_measured_m_s the camera's surface
    velocity then (u_t with no reaction time); h_initial_over_d the window's mean h when the ramp
    began (h_start, or the previous deposit in :func:`erosion_repeat`)."""

    theta_start_deg: jax.Array
    t_start_s: jax.Array
    h_stop_over_d: jax.Array
    t_stop_s: jax.Array
    detected: jax.Array
    stopped: jax.Array
    mass_in_over_d2: jax.Array
    mass_out_over_d2: jax.Array
    mass_left_over_d2: jax.Array
    num_steps: jax.Array
    exhausted: jax.Array
    theta_threshold_deg: jax.Array
    t_hold_s: jax.Array
    u_t_measured_m_s: jax.Array
    h_initial_over_d: jax.Array


def chute_protocol(rate_deg_s=1.0, u_t=0.1, theta0_deg=LAB_THETA0_DEG) -> Protocol:
    """The laboratory ramp: rest at theta0_deg (14.3), tilt at rate_deg_s, hold once u_t is seen."""
    return Protocol.start(rate_deg_s, u_t, theta0_deg, hold=True)


def _is_pf(rheology) -> bool:
    return isinstance(rheology, PouliquenForterre)


def _pf_cell(law: PouliquenForterre, material: Material) -> PFCell:
    """The law in solver units (L in d)."""
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return PFCell(tan1=f(law.tan1), tan2=f(law.tan2), tan3=f(law.tan3), beta=f(law.beta),
                  L=f(law.L_m / material.d), gamma=f(law.gamma), kappa=f(law.kappa))


def open_chute_args(h_start, protocol: Protocol, rheology: Rheology | PouliquenForterre, material: Material,
                    geometry: ChuteGeometry) -> OpenChuteArgs:
    """Dimensionless, checked :class:`~granular_jax.continuum.saint_venant.OpenChuteArgs` from SI
    inputs (h_start [m]); ``rheology`` a mu(I) :class:`Rheology` or a
    :class:`~granular_jax.rheology.PouliquenForterre` law. Needs
    float64 (``jax_enable_x64``; the CLI sets it): in float32 the runs end "not detected" (measured)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError("the open chute needs float64: call jax.config.update('jax_enable_x64', True) "
                           "before using it (in float32 its runs end 'not detected')")
    h_start = check_positive("h_start", h_start, "m")
    material = material.validate()
    pf = None
    if _is_pf(rheology):
        pf = _pf_cell(rheology.validate(), material)
        mu_s = beta = jnp.nan  # unused: the law is pf
    else:
        if not _traced(rheology):  # concrete: the documented ranges (params.RANGES) before any solve
            Rheology(rheology.mu_s, rheology.beta).validate()
        mu_s = check_positive("mu_s", rheology.mu_s)
        beta = check_positive("beta", rheology.beta)
    p = protocol.in_time_unit(material.time_scale)
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=float), p)
    return OpenChuteArgs(H0=jnp.asarray(h_start / material.d, dtype=float),
                         dx=jnp.asarray(geometry.length_m / geometry.n_cells / material.d, dtype=float),
                         mu_s=jnp.asarray(mu_s, dtype=float), beta=jnp.asarray(beta, dtype=float),
                         phi=jnp.asarray(material.phi, dtype=float), protocol=p,
                         t_detect=jnp.asarray(jnp.inf, dtype=float), pf=pf)


def _check_u_stop(u_stop, rheology):
    """u_stop > 0 for mu(I) (its drainage never comes to rest), >= 0 for Pouliquen-Forterre."""
    if _is_pf(rheology):
        return check_nonnegative("u_stop", u_stop, "m/s")
    return check_positive("u_stop", u_stop, "m/s (0 only with the Pouliquen-Forterre law: mu(I) never comes to rest)")


def _dtmax(h_max, args: OpenChuteArgs, options: ChuteOptions):
    return options.cfl * args.dx / (2.5 * jnp.sqrt(h_max) + 2.0)


def _camera(y, weights):
    """(surface velocity u_s = 5 u / 3, mean h) over the window, dimensionless."""
    h, q = y[0], y[1]
    return SURFACE_FACTOR * jnp.sum(weights * velocity(h, q)), jnp.sum(weights * h)


def _solve(args, y0, t0, t1, geometry, options, saveat, cond_fn=None):
    # Events fire when their function rises through 0 (a layer released from rest starts below
    # u_stop). Under vmap diffrax root-finds every member once one has an event; a member without
    # one gets the function t_end - t, not bracketed by [t_prev, t_end] (its value at t_end is 0),
    # which plain Bisection rejects: expanding the interval finds that root (t_end) instead.
    finder = optx.Bisection(rtol=1e-12, atol=1e-12, expand_if_necessary=True)
    event = None if cond_fn is None else dfx.Event(cond_fn, root_finder=finder, direction=True)
    dtmax = _dtmax(jnp.max(y0[0]), args, options)
    return dfx.diffeqsolve(
        dfx.ODETerm(vector_field(geometry.outlet)), OpenChuteEuler(outlet=geometry.outlet), t0=t0, t1=t1,
        dt0=0.5 * dtmax, y0=y0, args=args, saveat=saveat,
        stepsize_controller=dfx.PIDController(rtol=options.rtol, atol=options.atol, dtmax=dtmax),
        event=event, max_steps=options.max_steps, adjoint=dfx.RecursiveCheckpointAdjoint(), throw=False)


def _onset_time(args: OpenChuteArgs, y0, geometry: ChuteGeometry, t_limit):
    """Where the ramp's solve starts: 0, or with the Pouliquen-Forterre law and y0 at rest
    everywhere the time the ramp reaches the layer's onset angle
    (:func:`~granular_jax.continuum.saint_venant.rest_onset_theta`; nothing moves before it, and
    theta_start then follows zeta3 in reverse mode), within [0, t_limit]."""
    zero = jnp.zeros_like(args.H0)
    if args.pf is None:
        return zero
    tan_on = rest_onset_theta(y0[0], args.dx, args.pf, geometry.outlet)
    known = jnp.all(y0[1] == 0) & jnp.isfinite(tan_on) & (args.protocol.theta_dot > 0)
    t_on = args.protocol.time_at(jnp.arctan(jnp.where(known, tan_on, 0.0)))
    return jnp.where(known, jnp.clip(t_on, 0.0, t_limit), zero)


def _initial(args: OpenChuteArgs, n: int):
    """The uniform layer at rest: (h, q, out)."""
    return jnp.full((n,), 1.0) * args.H0, jnp.zeros((n,)), jnp.zeros((1,))


REST_FLOOR_M_S = 1e-12
"""With u_stop = 0 (Pouliquen-Forterre) the hold ends when the window's u_s falls below this
[m/s]: the exact friction step leaves cells at rest at exactly 0, so this is rest itself."""


def _stop_condition(protocol: Protocol, u_stop, weights, u_scale):
    """Event function of the hold: u_stop - u_s(window) (the stop crossing of ``Protocol``);
    u_stop = 0 stands for :data:`REST_FLOOR_M_S` (an event needs a sign change)."""
    u_stop = jnp.asarray(u_stop, dtype=float)
    u_stop = jnp.where(u_stop > 0, u_stop, REST_FLOOR_M_S)
    stop_p = eqx.tree_at(lambda p: (p.u_threshold, p.is_stop), protocol,
                         (u_stop, jnp.ones_like(jnp.asarray(protocol.is_stop, dtype=float))))

    def stopped(t, y, args, **kwargs):
        return stop_p.crossing(_camera(y, weights)[0] * u_scale)

    return stopped


def _ramp_condition(weights, u_scale):
    """Event function of the ramp: the larger of the detection crossing (relative to u_t) and
    the drained crossing (relative to the window's initial h, ``args.H0``); returns (cond_fn,
    is_detection(y))."""

    def parts(y, args):
        u_cam, h_cam = _camera(y, weights)
        return args.protocol.crossing(u_cam * u_scale) / args.protocol.u_threshold, DRAINED_FRACTION - h_cam / args.H0

    def cond(t, y, args, **kwargs):
        return jnp.maximum(*parts(y, args))

    def is_detection(y, args):
        a, b = parts(y, args)
        return a >= b

    return cond, is_detection


def _last(sol):
    return jax.tree_util.tree_map(lambda a: a[-1], sol.ys)


def _saveat(ts, n, t_react=None):
    """The end of the solve (the event, always the last SubSaveAt), with n > 0 also the times ts,
    and with ``t_react`` also that one time (first): subs (react?, ts?, t1)."""
    subs = ([] if t_react is None else [dfx.SubSaveAt(ts=jnp.reshape(t_react, (1,)))]) + \
        ([dfx.SubSaveAt(ts=ts)] if n else []) + [dfx.SubSaveAt(t1=True)]
    if len(subs) == 1:
        return dfx.SaveAt(t1=True)
    return dfx.SaveAt(subs=tuple(subs))


def _final(sol):
    """(t, y) at the end of a solve saved by :func:`_saveat`."""
    if isinstance(sol.ts, tuple):
        return sol.ts[-1][-1], jax.tree_util.tree_map(lambda a: a[-1], sol.ys[-1])
    return sol.ts[-1], _last(sol)


class _Run(eqx.Module):
    """The pieces of one run that :func:`_result` and :func:`erosion_history` read."""

    args: OpenChuteArgs
    weights: jax.Array
    s1: dfx.Solution
    s2: dfx.Solution
    detected: jax.Array
    stopped: jax.Array
    t_react: jax.Array
    y0: tuple
    ts_ramp: jax.Array  # the ramp's sample times (before the onset the state is y0)


def _run(h_start, protocol, u_stop, rheology, material, geometry, options, n_ramp=0, n_hold=0, ramp_step_deg=0.1,
         reaction_s=0.0, y0=None) -> _Run:
    """Both phases, with the events; with n_ramp / n_hold > 0 also saved on the way (samples after
    an event are inf): the ramp every ramp_step_deg of tilt from t = 0, the hold at times
    t_start + geomspace(0.01 s, t_hold_max_s). The tilt goes on for ``reaction_s`` [s] after the
    detection, then the angle is held. ``y0``: the initial state (h, q, out) in solver units
    (None: the uniform layer h_start at rest; else h_start is the window's mean h of y0)."""
    args = open_chute_args(h_start, protocol, rheology, material, geometry)
    u_stop = _check_u_stop(u_stop, rheology)
    reaction_s = check_nonnegative("reaction_s", reaction_s, "s")
    if y0 is None:
        y0 = _initial(args, geometry.n_cells)
    weights = jnp.asarray(geometry.camera_weights())
    u_scale = material.velocity_scale
    ramp_cond, is_detection = _ramp_condition(weights, u_scale)
    t_limit = args.protocol.limit_time(options.theta_limit_deg)
    t_hold = options.t_hold_max_s / material.time_scale
    t0 = _onset_time(args, y0, geometry, t_limit)
    ts1 = jnp.minimum(jnp.arange(n_ramp, dtype=float) * (jnp.deg2rad(ramp_step_deg) / jnp.abs(args.protocol.theta_dot)),
                      t_limit)
    save1 = _saveat(jnp.maximum(ts1, t0), n_ramp)
    s1 = _solve(args, y0, t0, t_limit, geometry, options, save1, ramp_cond)
    t_det, y_det = _final(s1)
    detected = (s1.result == dfx.RESULTS.event_occurred) & is_detection(y_det, args)
    t_react = t_det + jnp.asarray(reaction_s, dtype=float) / material.time_scale
    args2 = eqx.tree_at(lambda a: a.t_detect, args, t_react)
    t_end = jnp.where(detected, t_react + t_hold, t_det + 1e-9 * t_hold)  # no hold without a detection
    ts2 = jnp.minimum(t_det + jnp.geomspace(0.01, options.t_hold_max_s, max(n_hold, 1)) / material.time_scale, t_end)
    save2 = _saveat(ts2, n_hold, jnp.minimum(t_react, t_end))
    s2 = _solve(args2, y_det, t_det, t_end, geometry, options, save2,
                _stop_condition(protocol, u_stop, weights, u_scale))
    stopped = detected & (s2.result == dfx.RESULTS.event_occurred)
    return _Run(args, weights, s1, s2, detected, stopped, t_react, y0, ts1)


def erosion_run(
    h_start,
    protocol: Protocol,
    u_stop,
    rheology: Rheology | PouliquenForterre = Rheology(),
    material: Material = Material(),
    geometry: ChuteGeometry = ChuteGeometry(),
    options: ChuteOptions = ChuteOptions(),
    reaction_s=0.0,
) -> ErosionResult:
    """One run of the laboratory protocol (module docstring): theta_start, h_stop, t_start, t_stop.

    h_start [m]: the layer filled at protocol.theta0; protocol: :func:`chute_protocol` (a ramp
    that holds); u_stop [m/s]: > 0 for mu(I), >= 0 for a :class:`~granular_jax.rheology.PouliquenForterre` law (0: the
    window at rest); reaction_s [s] >= 0: the tilt goes on that long after the detection. Pure:
    vmap over h_start, the protocol's leaves, u_stop and the rheology; differentiable (reverse mode)
    through both detection events: d theta_start and d t_stop match finite differences (0.2 %,
    0.8 %, mu(I) tests); d h_stop is a near cancellation of the state's sensitivity and dh/dt
    times dt_stop: 0.05 % with steps at the CFL cap (rtol = atol large), 3.5 % with
    error-controlled steps (diffrax holds their sizes fixed in reverse mode).
    """
    return _result(_run(h_start, protocol, u_stop, rheology, material, geometry, options, reaction_s=reaction_s),
                   geometry, material)


def _result(run: _Run, geometry, material) -> ErosionResult:
    args, weights, s1, s2 = run.args, run.weights, run.s1, run.s2
    detected, stopped = run.detected, run.stopped
    t_det = _final(s1)[0]
    t_end, y_end = _final(s2)
    _, h_cam = _camera(y_end, weights)
    ts = material.time_scale
    # the state when the tilt stops (inf if the run ended before: a diffrax sample past the event)
    y_react = jax.tree_util.tree_map(lambda a: a[0], s2.ys[0])
    h_r, q_r = (jnp.where(jnp.isfinite(a), a, 0.0) for a in y_react[:2])
    u_meas = _camera((h_r, q_r), weights)[0] * material.velocity_scale
    reached = detected & jnp.all(jnp.isfinite(y_react[0])) & (run.t_react <= t_end)
    t_tilt = jnp.minimum(run.t_react, t_end)
    return ErosionResult(
        theta_start_deg=jnp.where(detected, jnp.rad2deg(args.protocol.theta(t_tilt)), jnp.nan),
        t_start_s=jnp.where(detected, t_det * ts, jnp.nan),
        h_stop_over_d=jnp.where(stopped, h_cam, jnp.nan),
        t_stop_s=jnp.where(stopped, t_end * ts, jnp.nan),
        detected=detected,
        stopped=stopped,
        mass_in_over_d2=jnp.sum(run.y0[0]) * args.dx,
        mass_out_over_d2=y_end[2][0] - run.y0[2][0],
        mass_left_over_d2=jnp.sum(y_end[0]) * args.dx,
        num_steps=s1.stats["num_accepted_steps"] + s2.stats["num_accepted_steps"],
        exhausted=(s1.result == dfx.RESULTS.max_steps_reached) | (s2.result == dfx.RESULTS.max_steps_reached),
        theta_threshold_deg=jnp.where(detected, jnp.rad2deg(args.protocol.theta(t_det)), jnp.nan),
        t_hold_s=jnp.where(detected, t_tilt * ts, jnp.nan),
        u_t_measured_m_s=jnp.where(reached, u_meas, jnp.nan),
        h_initial_over_d=_camera(run.y0, weights)[1],
    )


def erosion_history(
    h_start,
    protocol: Protocol,
    u_stop,
    rheology: Rheology | PouliquenForterre = Rheology(),
    material: Material = Material(),
    geometry: ChuteGeometry = ChuteGeometry(),
    options: ChuteOptions = ChuteOptions(),
    n_ramp: int = 100,
    n_hold: int = 100,
    ramp_step_deg: float = 0.1,
    reaction_s=0.0,
    y0=None,
):
    """h(x, t) and u_s(x, t) of one run (paper Fig. 5c), saved during the run itself: the ramp every
    ``ramp_step_deg`` (0.1 deg) of tilt from the start (n_ramp samples), the hold at n_hold times
    t_start + geomspace(0.01 s, ``options.t_hold_max_s``) (the hold decays as 1 / t). Samples
    past detection (ramp) or past t_stop (hold) are NaN, as is the hold of a run never detected.

    Returns (ErosionResult, dict): ``t_s`` (n_ramp + n_hold,), ``theta_deg`` (same),
    ``h_over_d`` and ``u_s_m_s`` (n_ramp + n_hold, N), ``u_camera_m_s``, ``h_camera_over_d``
    (n_ramp + n_hold,). Pure and vmappable as :func:`erosion_run`; ``y0``: the initial state (h, q, out) in solver
    units (None: the uniform layer h_start at rest).
    """
    run = _run(h_start, protocol, u_stop, rheology, material, geometry, options, n_ramp, n_hold, ramp_step_deg,
               reaction_s, y0)
    res = _result(run, geometry, material)
    return res, _history(run, material)


def _history(run: _Run, material):
    args, weights, s1, s2, detected = run.args, run.weights, run.s1, run.s2, run.detected
    (t1, y1), (t2, y2) = (jnp.where(jnp.isfinite(s1.ts[0]), run.ts_ramp, jnp.inf), s1.ys[0]), (s2.ts[1], s2.ys[1])
    t_stop = _final(s2)[0]
    ok = jnp.concatenate([jnp.isfinite(t1) & (t1 <= _final(s1)[0]), jnp.isfinite(t2) & detected & (t2 < t_stop)])
    t = jnp.where(ok, jnp.concatenate([t1, t2]), jnp.nan)
    h = jnp.where(ok[:, None], jnp.concatenate([y1[0], y2[0]]), jnp.nan)
    q = jnp.where(ok[:, None], jnp.concatenate([y1[1], y2[1]]), jnp.nan)
    u_s = SURFACE_FACTOR * velocity(jnp.where(ok[:, None], h, 1.0), jnp.where(ok[:, None], q, 0.0))
    u_s = jnp.where(ok[:, None], u_s * material.velocity_scale, jnp.nan)
    t_tilt = jnp.where(detected, run.t_react, jnp.inf)
    return dict(
        t_s=t * material.time_scale,
        theta_deg=jnp.rad2deg(args.protocol.theta(t, t_tilt)),
        h_over_d=h,
        u_s_m_s=u_s,
        u_camera_m_s=u_s @ weights,
        h_camera_over_d=h @ weights,
    )


def erosion_repeat(
    h_start,
    protocol: Protocol,
    u_stop,
    n_runs: int,
    rheology: Rheology | PouliquenForterre = Rheology(),
    material: Material = Material(),
    geometry: ChuteGeometry = ChuteGeometry(),
    options: ChuteOptions = ChuteOptions(),
    reaction_s=0.0,
    n_ramp: int = 0,
    n_hold: int = 0,
    ramp_step_deg: float = 0.1,
):
    """The paper's repeated protocol: run 0 is :func:`erosion_run` from the filled layer; run k > 0
    starts from the state run k - 1 ended in (its deposit, where the camera saw u_stop) and ramps
    again at the same rate from the angle run k - 1 held, until the camera sees u_t again, tilts on
    for ``reaction_s``, holds, and stops. One ``lax.scan`` over the n_runs (static) runs.

    Returns an :class:`ErosionResult` whose leaves have a leading axis (n_runs,): theta_start_deg
    (the held angle) and h_stop_over_d of each run, h_initial_over_d (the window's mean h when the
    run's ramp began: h_start, then the previous deposit), u_t_measured_m_s. A run after one that
    was not detected or did not stop is reported not detected (NaN). With n_ramp / n_hold > 0
    also the history dict of :func:`erosion_history` per run (leading axis n_runs), as (result, dict).
    """
    if int(n_runs) < 1:
        raise ValueError(f"repeat must be >= 1 (the number of runs), got {n_runs}")
    d = material.d
    first = _initial(open_chute_args(h_start, protocol, rheology, material, geometry), geometry.n_cells)

    def body(carry, _):
        y0, theta0, ok = carry
        p = eqx.tree_at(lambda q: q.theta0, protocol, theta0)
        h0 = _camera(y0, jnp.asarray(geometry.camera_weights()))[1] * d
        run = _run(h0, p, u_stop, rheology, material, geometry, options, n_ramp, n_hold, ramp_step_deg, reaction_s,
                   y0)
        res = _result(run, geometry, material)
        res = jax.tree_util.tree_map(lambda a: jnp.where(ok, a, jnp.nan) if jnp.issubdtype(a.dtype, jnp.floating)
                                     else jnp.where(ok, a, jnp.zeros_like(a)), res)
        y_end = _final(run.s2)[1]
        theta_next = jnp.deg2rad(jnp.where(res.detected, res.theta_start_deg, 0.0))
        ok_next = ok & res.detected & res.stopped
        out = (res, _history(run, material)) if (n_ramp or n_hold) else res
        return (y_end, jnp.where(ok_next, theta_next, theta0), ok_next), out

    theta0 = jnp.asarray(protocol.theta0, dtype=float)
    _, out = jax.lax.scan(body, (first, theta0, jnp.asarray(True)), None, length=int(n_runs))
    return out


def drainage(
    h_start,
    theta_deg,
    u_stop,
    ts,
    rheology: Rheology | PouliquenForterre = Rheology(),
    material: Material = Material(),
    geometry: ChuteGeometry = ChuteGeometry(),
    options: ChuteOptions = ChuteOptions(),
):
    """The hold alone: a uniform layer h_start [m] released from rest at a fixed theta_deg at
    t = 0, until u_s over the window falls below u_stop [m/s] (after rising above it), and a
    second solve saved at ts [s] (sorted, > 0). Returns dict h_stop_over_d, t_stop_s, stopped,
    mass_in/out/left_over_d2 (at t_stop), h_end_over_d (N,: the layer at t_stop, or at the hold
    limit), h_over_d (len(ts), N), u_s_m_s (len(ts), N). ``rheology``: as :func:`erosion_run`."""
    theta_deg = check_range("theta", theta_deg, -90.0, 90.0, "deg")
    protocol = Protocol.constant(theta_deg)
    args = open_chute_args(h_start, protocol, rheology, material, geometry)
    u_stop = _check_u_stop(u_stop, rheology)
    weights = jnp.asarray(geometry.camera_weights())
    t = jnp.asarray(ts, dtype=float) / material.time_scale
    t1 = options.t_hold_max_s / material.time_scale
    y0, t0 = _initial(args, geometry.n_cells), jnp.zeros_like(args.H0)
    sol = _solve(args, y0, t0, jnp.asarray(t1, dtype=float), geometry, options, dfx.SaveAt(t1=True),
                 _stop_condition(protocol, u_stop, weights, material.velocity_scale))
    stopped = sol.result == dfx.RESULTS.event_occurred
    h, q, out = _last(sol)
    saved = _solve(args, y0, t0, t[-1], geometry, options, dfx.SaveAt(ts=t))
    return dict(h_stop_over_d=jnp.where(stopped, h @ weights, jnp.nan), h_end_over_d=h,
                t_stop_s=jnp.where(stopped, sol.ts[-1] * material.time_scale, jnp.nan), stopped=stopped,
                mass_out_over_d2=out[0], mass_left_over_d2=jnp.sum(h) * args.dx,
                mass_in_over_d2=args.H0 * geometry.n_cells * args.dx, h_over_d=saved.ys[0],
                u_s_m_s=SURFACE_FACTOR * velocity(saved.ys[0], saved.ys[1]) * material.velocity_scale)


def h_stop_kinematic(theta, u_stop, rheology: Rheology = Rheology(), material: Material = Material(), x=None):
    """The deposit h_stop [m] of kinematic-wave drainage at a held angle theta [rad].

    Far from both ends, a thin layer (h << x (tan theta - mu_s)) is in local equilibrium,
    tan theta = mu(I), so u_s = 5 u / 3 = A h^(3/2), A = 2 (tan theta - mu_s) sqrt(phi g cos theta)
    / (3 beta d) (eq 6), the flux is q = 3 A h^(5/2) / 5 and h_t + q_x = 0 is a kinematic wave
    with speed dq/dh = 3 u_s / 2. From the closed upper end (h = 0 at x = 0) a centred
    rarefaction h(x, t) = (2 x / (3 A t))^(2/3) leaves u_s = 2 x / (3 t) whatever the material;
    the run stops when u_s(x_c) = u_stop, at t_stop = 2 x_c / (3 u_stop), where

        h_stop = (u_stop / A)^(2/3) = [3 beta d u_stop / (2 (tan theta - mu_s) sqrt(phi g cos theta))]^(2/3),

    eq 7 with u_t -> u_stop, independent of x_c and of the chute length. With ``x`` [m] (the
    camera), the first correction: in the fan dh/dx = 2 h / (3 x), so the hydrostatic pressure
    lowers the driving slope to tan theta - 2 h / (3 x), and h_stop solves
    u_stop = 2 (tan theta - mu_s - 2 h / (3 x)) sqrt(phi g cos theta) h^(3/2) / (3 beta d)
    on the rising branch h < 0.9 x (tan theta - mu_s) (bisection; NaN where u_stop is above that
    branch's maximum: then the layer is not thin and the correction is meaningless).
    """
    pref = 2.0 * jnp.sqrt(material.phi * material.g * jnp.cos(theta)) / (3.0 * rheology.beta * material.d)
    excess = jnp.tan(theta) - rheology.mu_s
    h = (u_stop / (pref * excess)) ** (2.0 / 3.0)
    if x is None:
        return h
    hi = 0.9 * x * excess

    def g(hh):
        return pref * (excess - 2.0 * hh / (3.0 * x)) * hh**1.5 - u_stop

    def body(_, lohi):
        lo, up = lohi
        mid = 0.5 * (lo + up)
        below = g(mid) < 0
        return jnp.where(below, mid, lo), jnp.where(below, up, mid)

    lo, up = jax.lax.fori_loop(0, 80, body, (h, hi))
    return jnp.where((g(hi) >= 0) & (h < hi), 0.5 * (lo + up), jnp.nan)


def quasi_static(h_start, u_t, u_stop, rheology: Rheology | PouliquenForterre = Rheology(),
                 material: Material = Material()):
    """The protocol without inertia, far from both ends: theta_start = eq 7 at h_start and u_t
    (any rate), then the kinematic-wave deposit :func:`h_stop_kinematic` at that angle. With a
    :class:`~granular_jax.rheology.PouliquenForterre` law: theta_start = arctan mu_s(h_start) (any u_t: the layer starts
    there and, friction weakening, reaches any u_t at once) and h_stop(theta_start) (any u_stop).
    Returns (theta_start [rad], h_stop [m])."""
    if _is_pf(rheology):
        law = rheology.validate()
        theta = law.theta_start(h_start)
        return theta, law.h_stop(theta)
    theta = theta_start_qs(h_start, u_t, rheology, material)
    return theta, h_stop_kinematic(theta, u_stop, rheology, material)


@jax.jit(static_argnames=("geometry", "options", "n_ramp", "n_hold", "n_repeat"))
def _history_batch(cols, theta0_deg, rheology, material, geometry, options, n_ramp, n_hold, n_repeat):
    """:func:`erosion_repeat` with histories, vmapped over rows (h_start / d, rate, u_t, u_stop,
    reaction_s); compiled once per (geometry, options, sizes, chunk)."""

    def one(row):
        p = Protocol.start(row[1], row[2], theta0_deg, hold=True)
        return erosion_repeat(row[0] * material.d, p, row[3], n_repeat, rheology, material, geometry, options,
                              row[4], n_ramp, n_hold)

    return jax.vmap(one)(cols)


def law_columns(rheology: Rheology | PouliquenForterre, n: int) -> dict:
    """The friction law's columns of erosion.csv (:data:`granular_jax.tables.EROSION`), n rows."""
    full = lambda v: np.full(n, float(v))  # noqa: E731
    if _is_pf(rheology):
        return dict(friction=np.full(n, "pouliquen", dtype=object), mu_s=full(np.nan), beta=full(np.nan),
                    zeta1_deg=full(rheology.zeta1_deg), zeta2_deg=full(rheology.zeta2_deg),
                    zeta3_deg=full(rheology.zeta3_deg), beta_pf=full(rheology.beta), L_m=full(rheology.L_m),
                    gamma=full(rheology.gamma), kappa=full(rheology.kappa))
    return dict(friction=np.full(n, "local", dtype=object), mu_s=full(rheology.mu_s), beta=full(rheology.beta))


def erosion_sweep(
    h_start_over_d,
    rate_deg_s,
    u_t,
    u_stop=(0.005,),
    rheology: Rheology | PouliquenForterre = Rheology(),
    material: Material = Material(),
    geometry: ChuteGeometry = ChuteGeometry(),
    options: ChuteOptions = ChuteOptions(),
    theta0_deg: float = LAB_THETA0_DEG,
    n_ramp: int = 60,
    n_hold: int = 100,
    chunk: int = 4,
    progress: bool | None = None,
    reaction_s: float = 0.0,
    n_repeat: int = 1,
):
    """Every combination of h_start/d x rate [deg/s] x u_t [m/s] x u_stop [m/s] (one rheology: mu(I)
    or Pouliquen-Forterre), each a sequence of ``n_repeat`` runs (:func:`erosion_repeat`, the tilt
    going on ``reaction_s`` [s] after each detection), as one compiled, vmapped call fed in chunks
    of ``chunk`` sequences (one compile; a tqdm bar with the total when ``progress`` is not False).

    Returns (rows, hist): rows is a dict of numpy columns, one entry per run (sequence-major: the
    n_repeat runs of a sequence follow each other; the :data:`granular_jax.tables.EROSION` columns
    plus ``detected``, ``stopped``, ``num_steps``, mass columns and the quasi-static
    ``theta_start_qs_deg``, ``h_stop_qs_over_d``); hist the saved h(x, t), u_s(x, t) of each run
    (leading axis: run) and ``x_m`` (N,).
    """
    grid = list(itertools.product(h_start_over_d, rate_deg_s, u_t, u_stop))
    for name, k, unit in (("h_start", 0, "grain diameters"), ("rate", 1, "deg/s"), ("u_t", 2, "m/s")):
        check_positive(name, [g[k] for g in grid], unit)
    _check_u_stop([g[3] for g in grid], rheology)
    check_nonnegative("reaction_s", reaction_s, "s")
    n_repeat = int(n_repeat)
    if n_repeat < 1:
        raise ValueError(f"repeat must be >= 1 (the number of runs), got {n_repeat}")
    rheology, material = rheology.validate(), material.validate()
    cols = np.array([(*g, float(reaction_s)) for g in grid], dtype=float)
    n = len(cols)
    chunk = max(1, min(chunk, n))
    pad = (-n) % chunk
    cols = np.concatenate([cols, np.repeat(cols[-1:], pad, axis=0)])
    d = float(material.d)

    outs = []
    bar = tqdm(total=n, desc="erosion runs", unit="run", disable=progress is False)
    theta0 = jnp.asarray(theta0_deg, dtype=float)
    for i in range(0, len(cols), chunk):
        outs.append(jax.device_get(_history_batch(jnp.asarray(cols[i:i + chunk]), theta0, rheology, material,
                                                  geometry, options, n_ramp, n_hold, n_repeat)))
        bar.update(min(chunk, n - i))
    bar.close()

    def flat(a):  # (sequence, repeat, ...) -> (run, ...)
        a = np.concatenate(a)[:n]
        return a.reshape((n * n_repeat,) + a.shape[2:])

    res = jax.tree_util.tree_map(lambda *a: flat(a), *[o[0] for o in outs])
    hist = {k: flat([o[1][k] for o in outs]) for k in outs[0][1]}
    hist["x_m"] = geometry.centres_m()
    cols = np.repeat(cols[:n], n_repeat, axis=0)
    m = len(cols)
    th_qs, h_qs = jax.vmap(lambda h, ut, us: quasi_static(h * d, ut, us, rheology, material))(
        jnp.asarray(cols[:, 0]), jnp.asarray(cols[:, 2]), jnp.asarray(cols[:, 3]))
    h_init = np.asarray(res.h_initial_over_d)
    rows = dict(
        h_start_over_d=cols[:, 0], rate_deg_s=cols[:, 1], u_t_m_s=cols[:, 2], u_stop_m_s=cols[:, 3],
        length_m=np.full(m, geometry.length_m), camera_m=np.full(m, geometry.camera_m),
        window_m=np.full(m, geometry.window_m),
        theta_start_deg=np.asarray(res.theta_start_deg), h_stop_over_d=np.asarray(res.h_stop_over_d),
        delta_h_over_d=h_init - np.asarray(res.h_stop_over_d),
        t_start_s=np.asarray(res.t_start_s), t_stop_s=np.asarray(res.t_stop_s),
        **law_columns(rheology, m),
        phi=np.full(m, float(material.phi)), d_m=np.full(m, d),
        theta_start_qs_deg=np.rad2deg(np.asarray(th_qs)), h_stop_qs_over_d=np.asarray(h_qs) / d,
        detected=np.asarray(res.detected, bool), stopped=np.asarray(res.stopped, bool),
        mass_in_over_d2=np.asarray(res.mass_in_over_d2), mass_out_over_d2=np.asarray(res.mass_out_over_d2),
        mass_left_over_d2=np.asarray(res.mass_left_over_d2), num_steps=np.asarray(res.num_steps, int),
        exhausted=np.asarray(res.exhausted, bool), outlet=np.full(m, geometry.outlet, dtype=object),
        reaction_s=cols[:, 4], repeat=np.tile(np.arange(n_repeat), n), h_initial_over_d=h_init,
        theta_threshold_deg=np.asarray(res.theta_threshold_deg), t_hold_s=np.asarray(res.t_hold_s),
        u_t_measured_m_s=np.asarray(res.u_t_measured_m_s),
    )
    return rows, hist


def erosion_dataset(rows: dict, hist: dict):
    """The ``xarray.Dataset`` of an :func:`erosion_sweep` (erosion.nc): h_over_d and u_s_m_s
    (run, sample, x_m), t_s, theta_deg, u_camera_m_s (run, sample), and every column of ``rows``
    (run,); samples as :func:`erosion_history` saves them (60 on the ramp, 100 on the hold)."""
    import xarray as xr  # slow to import; only the dataset writers need it (as sweep.sweep)

    n = len(rows["h_start_over_d"])
    return xr.Dataset(
        {"h_over_d": (("run", "sample", "x_m"), hist["h_over_d"]),
         "u_s_m_s": (("run", "sample", "x_m"), hist["u_s_m_s"]),
         "t_s": (("run", "sample"), hist["t_s"]),
         "theta_deg": (("run", "sample"), hist["theta_deg"]),
         "u_camera_m_s": (("run", "sample"), hist["u_camera_m_s"]),
         **{k: (("run",), np.asarray(v, dtype=str if k in ("outlet", "friction") else float))
            for k, v in rows.items()}},
        coords={"run": np.arange(n), "x_m": hist["x_m"]},
        attrs=dict(description="granular-jax erosion: depth-averaged open chute (paper Section III), mu(I) or "
                               "Pouliquen-Forterre friction",
                   h_units="grain diameters", x="distance from the closed upper end [m]",
                   samples="60 on the ramp, every 0.1 deg of tilt from t = 0, then 100 on the hold at t_start + "
                           "geomspace(0.01 s, hold-max); NaN past detection (ramp) or past t_stop (hold)"),
    )
