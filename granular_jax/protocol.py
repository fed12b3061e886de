"""The start/stop inclination protocols (paper Fig. 1): one definition for DEM and continuum.

theta(t) = theta0 + theta_dot * t, with theta_dot > 0 for a start run (from rest at 8 deg)
and theta_dot < 0 for a stop run (from steady flow at 24 deg). The measured angle is theta
when the surface velocity u_top first crosses the threshold: upwards through u_t for a
start run, downwards to u_stop (or below: a thick fast layer may reverse) for a stop run.

:meth:`Protocol.crossing` is the real-valued detection function used by both models: it is
negative before detection and changes sign at it, so it serves directly as a diffrax event
condition (a boolean condition would give a zero gradient for the event time).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ._checks import check_nonnegative, check_positive, check_range

START_THETA0_DEG = 8.0
STOP_THETA0_DEG = 24.0
START_U_T = 0.1  # m/s, paper Fig. 3
STOP_U_CONTINUUM = 0.0  # m/s, the continuum arrests exactly
STOP_U_DEM = 7e-4  # m/s, grains rattle (paper section II.D.2)


class Protocol(eqx.Module):
    """A constant-rate inclination ramp with a detection threshold.

    theta0: initial angle [rad]; theta_dot: signed rate [rad/s];
    u_threshold: detection velocity [m/s]; is_stop: 1.0 for a stop run, 0.0 for a start run
    (a float leaf, so mixed start/stop batches vmap).
    """

    theta0: float
    theta_dot: float
    u_threshold: float
    is_stop: float

    @classmethod
    def start(cls, rate_deg_s=1.0, u_t=START_U_T, theta0_deg=START_THETA0_DEG) -> Protocol:
        """Start run: rest at theta0_deg, ramp up at rate_deg_s (> 0) until u_top >= u_t."""
        check_positive("rate", rate_deg_s, "deg/s (a magnitude: start ramps up)")
        check_positive("u_t", u_t, "m/s")
        check_range("theta0", theta0_deg, -90.0, 90.0, "deg")
        return cls(
            theta0=jnp.deg2rad(theta0_deg),
            theta_dot=jnp.deg2rad(rate_deg_s),
            u_threshold=jnp.asarray(u_t, dtype=float),
            is_stop=jnp.zeros_like(jnp.asarray(u_t, dtype=float)),
        )

    @classmethod
    def stop(cls, rate_deg_s=1.0, u_stop=STOP_U_CONTINUUM, theta0_deg=STOP_THETA0_DEG) -> Protocol:
        """Stop run: steady flow at theta0_deg, ramp down at rate_deg_s (a magnitude > 0)
        until u_top <= u_stop."""
        check_positive("rate", rate_deg_s, "deg/s (a magnitude: stop ramps down)")
        check_nonnegative("u_stop", u_stop, "m/s")
        check_range("theta0", theta0_deg, -90.0, 90.0, "deg")
        return cls(
            theta0=jnp.deg2rad(theta0_deg),
            theta_dot=-jnp.deg2rad(rate_deg_s),
            u_threshold=jnp.asarray(u_stop, dtype=float),
            is_stop=jnp.ones_like(jnp.asarray(u_stop, dtype=float)),
        )

    @classmethod
    def make(cls, protocol: str, rate_deg_s=1.0, threshold=None, theta0_deg=None) -> Protocol:
        """``make("start", 1.0, 0.1)`` or ``make("stop", 10.0)``; defaults from the paper."""
        if protocol == "start":
            return cls.start(rate_deg_s, START_U_T if threshold is None else threshold,
                             START_THETA0_DEG if theta0_deg is None else theta0_deg)
        if protocol == "stop":
            return cls.stop(rate_deg_s, STOP_U_CONTINUUM if threshold is None else threshold,
                             STOP_THETA0_DEG if theta0_deg is None else theta0_deg)
        raise ValueError(f"protocol must be one of start, stop; got {protocol!r}")

    def theta(self, t):
        """theta(t) [rad] for t [s] since the ramp began."""
        return self.theta0 + self.theta_dot * t

    def time_at(self, theta):
        """The time [s] at which the ramp passes theta [rad]."""
        return (theta - self.theta0) / self.theta_dot

    def crossing(self, u_top):
        """Detection function [m/s]: < 0 before detection, changes sign at detection.

        start: u_top - u_t;  stop: u_stop - u_top (arrest at u_stop = 0 gives exactly 0;
        a reversing layer gives > 0).
        """
        return jnp.where(self.is_stop > 0.5, self.u_threshold - u_top, u_top - self.u_threshold)
