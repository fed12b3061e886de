"""The inclination protocols (paper Fig. 1) and what "detected" means: one home for both models.

A run is theta(t) and a detection rule on the surface velocity u_top(t):

- start ramp: at rest at theta0 (8 deg), theta(t) = theta0 + |theta_dot| t, detected when
  u_top first reaches u_t (0.1 m/s, paper Fig. 3): theta_start;
- stop ramp: steady flow at theta0 (24 deg), theta(t) = theta0 - |theta_dot| t, detected when
  u_top first falls to u_stop (0 in the continuum, 7e-4 m/s in the DEM) or below (a thick
  fast layer may reverse): theta_stop;
- constant angle (steady runs, preparation stages): theta_dot = 0, never detected;
- a ramp that *holds*: ``hold = 1``, theta(t) = theta(min(t, t_detect)), i.e. the tilt stops
  at detection (the laboratory protocol of the paper's Section III).

A ramp that has not detected by |theta| = :data:`THETA_LIMIT_DEG` gives up (not detected).

:meth:`Protocol.crossing` is the real-valued detection function of both models: negative
before detection, >= 0 at and after it, so it is directly a diffrax event condition (a
boolean condition would give a zero gradient for the event time). The DEM's sampled
``u_top`` is averaged over a trailing window first (:func:`first_detection`).

Table columns (angles.csv, sweep.csv, result.json): ``protocol`` (start/stop/steady),
``rate_deg_s`` (a magnitude), ``u_t_m_s`` (the threshold of the row's protocol),
``theta0_deg``: :meth:`Protocol.from_columns` and :meth:`Protocol.columns`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_choice, check_nonnegative, check_positive, check_range

START_THETA0_DEG = 8.0  # deg: start ramps begin at rest here
STOP_THETA0_DEG = 24.0  # deg: stop ramps begin from steady flow here (and the DEM prepares at it)
LAB_THETA0_DEG = 14.3  # deg: the laboratory chute is filled at rest at this angle (Section III.A)
START_U_T = 0.1  # m/s, paper Fig. 3
STOP_U_CONTINUUM = 0.0  # m/s, the continuum arrests exactly
STOP_U_DEM = 7e-4  # m/s, grains rattle (paper section II.D.2)
THETA_LIMIT_DEG = 80.0  # deg: a ramp not detected by |theta| = this gives up
DETECT_WINDOW_S = 0.01  # s: the DEM's u_top is averaged over this trailing window before detection
KINDS = ("start", "stop", "steady")
FIELDS = ("theta0", "theta_dot", "u_threshold", "is_stop", "hold")  # the leaves of a Protocol


def _rad(deg):
    """deg -> rad as a strongly typed float array: a Python float would give a weakly typed one,
    and a jitted chunk given a start or stop protocol after a constant one (the same shapes)
    would be traced and compiled again (about 10 s a DEM program on this VM)."""
    return jnp.deg2rad(jnp.asarray(deg, dtype=float))


class Protocol(eqx.Module):
    """theta(t) and a detection threshold (all leaves traced, so batches vmap).

    theta0: initial angle [rad]; theta_dot: signed rate [rad/s] (> 0 start, < 0 stop, 0 for a
    constant angle); u_threshold: detection velocity [m/s] (inf: never detected);
    is_stop: 1.0 for a stop run, 0.0 otherwise; hold: 1.0 if the angle is held once detected.
    """

    theta0: float
    theta_dot: float
    u_threshold: float
    is_stop: float
    hold: float = 0.0

    # ------------------------------------------------------------------ constructors

    @classmethod
    def start(cls, rate_deg_s=1.0, u_t=START_U_T, theta0_deg=START_THETA0_DEG, hold=False) -> Protocol:
        """Start run: rest at theta0_deg, ramp up at rate_deg_s (> 0) until u_top >= u_t
        (then hold the angle if ``hold``)."""
        rate_deg_s = check_positive("rate", rate_deg_s, "deg/s (a magnitude: start ramps up)")
        u_t = check_positive("u_t", u_t, "m/s")
        theta0_deg = check_range("theta0", theta0_deg, -90.0, 90.0, "deg")
        u = jnp.asarray(u_t, dtype=float)
        return cls(theta0=_rad(theta0_deg), theta_dot=_rad(rate_deg_s), u_threshold=u,
                   is_stop=jnp.zeros_like(u), hold=jnp.full_like(u, float(bool(hold))))

    @classmethod
    def stop(cls, rate_deg_s=1.0, u_stop=STOP_U_CONTINUUM, theta0_deg=STOP_THETA0_DEG) -> Protocol:
        """Stop run: steady flow at theta0_deg, ramp down at rate_deg_s (a magnitude > 0)
        until u_top <= u_stop."""
        rate_deg_s = check_positive("rate", rate_deg_s, "deg/s (a magnitude: stop ramps down)")
        u_stop = check_nonnegative("u_stop", u_stop, "m/s")
        theta0_deg = check_range("theta0", theta0_deg, -90.0, 90.0, "deg")
        u = jnp.asarray(u_stop, dtype=float)
        return cls(theta0=_rad(theta0_deg), theta_dot=-_rad(rate_deg_s), u_threshold=u,
                   is_stop=jnp.ones_like(u), hold=jnp.zeros_like(u))

    @classmethod
    def constant(cls, theta_deg) -> Protocol:
        """A fixed angle (steady runs, preparation stages): theta_dot = 0, never detected."""
        theta_deg = check_range("angle", theta_deg, -90.0, 90.0, "deg")
        th = _rad(theta_deg)
        return cls(theta0=th, theta_dot=jnp.zeros_like(th), u_threshold=jnp.full_like(th, jnp.inf),
                   is_stop=jnp.zeros_like(th), hold=jnp.zeros_like(th))

    @classmethod
    def make(cls, protocol: str, rate_deg_s=1.0, threshold=None, theta0_deg=None, *, hold=False,
             dem=False) -> Protocol:
        """``make("start", 1.0, 0.1)``, ``make("stop", 10.0)`` or ``make("steady", theta0_deg=24)``.

        Defaults from the paper: theta0 8 deg (start) / 24 deg (stop, steady); thresholds
        u_t = 0.1 m/s, u_stop = 0 (continuum) or 7e-4 m/s (``dem=True``)."""
        check_choice("protocol", protocol, KINDS)
        if protocol == "start":
            return cls.start(rate_deg_s, START_U_T if threshold is None else threshold,
                             START_THETA0_DEG if theta0_deg is None else theta0_deg, hold=hold)
        if protocol == "stop":
            return cls.stop(rate_deg_s, default_threshold("stop", dem) if threshold is None else threshold,
                            STOP_THETA0_DEG if theta0_deg is None else theta0_deg)
        return cls.constant(STOP_THETA0_DEG if theta0_deg is None else theta0_deg)

    @classmethod
    def from_columns(cls, is_stop, rate_deg_s, u_t_m_s, theta0_deg, hold=0.0) -> Protocol:
        """A (batched) protocol from table columns, arrays of one length (or scalars):
        is_stop (bool / 0-1, or the strings start/stop), rate_deg_s (magnitudes > 0),
        u_t_m_s (the threshold), theta0_deg. Values may be traced (no checks then)."""
        if isinstance(is_stop, str) or (isinstance(is_stop, (list, tuple, np.ndarray))
                                        and np.asarray(is_stop).dtype.kind in "OUS"):
            names = np.atleast_1d(np.asarray(is_stop, dtype=str))
            for p in names:
                check_choice("protocol", str(p), ("start", "stop"))
            is_stop = (names == "stop").astype(float).reshape(np.shape(is_stop))
        stop = jnp.asarray(is_stop, dtype=float)
        rate = jnp.asarray(rate_deg_s, dtype=float)
        return cls(theta0=jnp.deg2rad(jnp.asarray(theta0_deg, dtype=float)),
                   theta_dot=jnp.where(stop > 0.5, -1.0, 1.0) * jnp.deg2rad(rate),
                   u_threshold=jnp.asarray(u_t_m_s, dtype=float) + jnp.zeros_like(stop), is_stop=stop,
                   hold=jnp.asarray(hold, dtype=float) + jnp.zeros_like(stop))

    @classmethod
    def of(cls, fields: dict) -> Protocol:
        """The protocol whose leaves are ``fields[name]`` for the names of :data:`FIELDS`
        (a row of a batch of solves; ``hold`` may be absent)."""
        return cls(**{k: fields[k] for k in FIELDS if k in fields})

    def columns(self) -> dict:
        """The table columns of a concrete protocol: protocol, rate_deg_s, u_t_m_s, theta0_deg."""
        stop = bool(np.asarray(self.is_stop).reshape(-1)[0] > 0.5)
        rate = float(np.rad2deg(abs(float(np.asarray(self.theta_dot).reshape(-1)[0]))))
        kind = "steady" if rate == 0.0 else ("stop" if stop else "start")
        u = float(np.asarray(self.u_threshold).reshape(-1)[0])
        return dict(protocol=kind, rate_deg_s=rate, u_t_m_s=u if np.isfinite(u) else None,
                    theta0_deg=float(np.rad2deg(float(np.asarray(self.theta0).reshape(-1)[0]))))

    def at_start(self) -> Protocol:
        """The constant angle at this protocol's initial angle (the very same theta0 leaf):
        the steady pre-flow of a stop ramp."""
        return eqx.tree_at(lambda p: (p.theta_dot, p.u_threshold, p.is_stop, p.hold), self,
                           (jnp.zeros_like(self.theta_dot), jnp.full_like(self.u_threshold, jnp.inf),
                            jnp.zeros_like(self.is_stop), jnp.zeros_like(self.hold)))

    def in_time_unit(self, time_unit) -> Protocol:
        """The same protocol with time measured in ``time_unit`` seconds (solver units)."""
        return eqx.tree_at(lambda p: p.theta_dot, self, self.theta_dot * time_unit)

    # ------------------------------------------------------------------ theta(t)

    def theta(self, t, t_detect=jnp.inf):
        """theta(t) [rad] for t [s] since the run began; a holding ramp stays at
        theta(t_detect) after its detection time ``t_detect`` [s]."""
        t_eff = jnp.where(self.hold > 0.5, jnp.minimum(t, t_detect), t)
        return self.theta0 + self.theta_dot * t_eff

    def time_at(self, theta):
        """The time [s] at which the ramp passes theta [rad]."""
        return (theta - self.theta0) / self.theta_dot

    def limit_time(self, limit_deg=THETA_LIMIT_DEG):
        """The time [s] at which the ramp passes +-limit_deg in its own direction (it gives up
        there, not detected)."""
        limit = jnp.where(self.is_stop > 0.5, -1.0, 1.0) * jnp.deg2rad(limit_deg)
        return self.time_at(limit)

    # ------------------------------------------------------------------ detection

    def crossing(self, u_top):
        """Detection function [m/s]: < 0 before detection, >= 0 at and after it.

        start: u_top - u_t;  stop: u_stop - u_top (arrest at u_stop = 0 gives exactly 0;
        a reversing layer gives > 0).
        """
        xp = _array_module(u_top, self.u_threshold, self.is_stop)
        return xp.where(self.is_stop > 0.5, self.u_threshold - u_top, u_top - self.u_threshold)

    def detected(self, u_top):
        """Whether u_top [m/s] meets this protocol's threshold (``crossing >= 0``)."""
        return self.crossing(u_top) >= 0


def _array_module(*values):
    """numpy for numpy/Python inputs (sampled series compare in float64), jax.numpy otherwise."""
    return np if all(isinstance(v, (np.ndarray, np.generic, float, int)) for v in values) else jnp


def default_threshold(protocol: str, dem: bool = False) -> float:
    """The paper's threshold [m/s]: u_t = 0.1 for start, u_stop = 0 (continuum) or 7e-4 (DEM)."""
    check_choice("protocol", protocol, ("start", "stop"))
    if protocol == "start":
        return START_U_T
    return STOP_U_DEM if dem else STOP_U_CONTINUUM


def past_limit(theta_deg, limit_deg=THETA_LIMIT_DEG):
    """Whether a ramp at theta_deg [deg] has gone past the angle at which it gives up."""
    return np.abs(np.asarray(theta_deg)) > limit_deg


def running_mean(x, t, window_s):
    """Trailing mean over the samples within ``window_s`` of each sample's time,
    t - window < t_k <= t (axis 0; t: (n,) increasing sample times, possibly uneven)."""
    x = np.asarray(x, float)
    t = np.asarray(t, float)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    lo = np.searchsorted(t, t - window_s, side="right")
    lo = np.minimum(lo, np.arange(len(t)))
    cnt = (np.arange(len(t)) + 1 - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return (c[1:] - c[lo]) / cnt


def first_detection(protocol: Protocol, t, u_top, window_s=DETECT_WINDOW_S, start: int = 0):
    """Detection on a sampled series (the DEM): u_top averaged over the trailing window,
    then :meth:`Protocol.detected`.

    t: (n,) sample times [s]; u_top: (n,) or (n, B) [m/s] with a batched protocol (leaves
    (B,)). ``start``: only samples from this index on are tested (the earlier ones fill
    their windows: a driver that tested them already passes the series' tail; start = n
    tests none). Returns
    (first, u_window): the index of the first detected sample per member ((B,) int, -1
    where never), and the windowed u_top (same shape as u_top).
    """
    u = running_mean(u_top, t, window_s)
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype=np.float64)[None, :] if u.ndim == 2
                               else np.asarray(a, dtype=np.float64), protocol)
    hit = np.asarray(p.detected(u[start:]))
    if hit.ndim == 1:
        hit = hit[:, None]
    if hit.shape[0] == 0:  # nothing left to test (start past the last sample)
        return np.full(hit.shape[1], -1), u
    first = np.where(hit.any(axis=0), hit.argmax(axis=0) + start, -1)
    return first, u
