"""Start and stop ramps: advance until the windowed u_top crosses its threshold (:func:`ramp`).

Detection is :func:`granular_jax.protocol.first_detection` (the one definition the DEM and
the continuum share): the running mean of u_top over ``window_s`` crosses u_t (start) or
u_stop (stop); a ramp gives up past :data:`granular_jax.protocol.THETA_LIMIT_DEG`.
"""

from __future__ import annotations

import numpy as np

from ..protocol import DETECT_WINDOW_S, first_detection, past_limit
from .driver import advance
from .series import series_si
from .sim import Sim


def detection(sim: Sim, window_s: float):
    """(first detected block per member or -1, windowed u_top, series) of the recorded
    ramp (:func:`granular_jax.protocol.first_detection` on the first member's times)."""
    s = series_si(sim)
    t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
    first, u = first_detection(sim.protocol, t, s["u_top_m_s"], window_s)
    return first, u, s


class RampDone:
    """``stop_when`` of a ramp: every member has detected (windowed u_top crossed its
    threshold in some chunk), or the ramp went past the angle at which it gives up. After
    each chunk only the newest chunk's samples are tested, each with its full trailing
    window (:func:`series_si` with ``last_s``), so the test costs the same at every chunk."""

    def __init__(self, window_s: float):
        self.window_s, self.seen = float(window_s), None

    def __call__(self, sim: Sim) -> bool:
        steps = np.asarray(sim.series["step"][-1])
        new = len(steps)  # samples of the newest chunk
        dt_s = float(np.asarray(sim.law.dt).reshape(-1)[0]) * sim.units.time
        span = (steps[-1].reshape(-1)[0] - steps[0].reshape(-1)[0]) * dt_s + self.window_s
        s = series_si(sim, last_s=span)
        t = s["t_s"] if s["t_s"].ndim == 1 else s["t_s"][:, 0]
        first, _ = first_detection(sim.protocol, t, s["u_top_m_s"], self.window_s, start=len(t) - new)
        hit = first >= 0  # in the newest chunk (the older ones were tested when they were new)
        self.seen = hit if self.seen is None else (self.seen | hit)
        return bool(np.all(self.seen)) or bool(past_limit(sim.theta_deg()))


def ramp(sim: Sim, *, window_s=DETECT_WINDOW_S, max_duration_s=60.0, on_chunk=None) -> tuple[Sim, dict]:
    """Start or stop run with ``sim.protocol``: advance until every member detects (windowed
    u_top crosses u_t / u_stop), theta passes +-THETA_LIMIT_DEG, or max_duration_s. Returns
    (the Sim at the end, dict(theta_detect_deg: theta at detection [deg], NaN where not
    detected; detected; u_top_window: the windowed u_top))."""
    sim = advance(sim, duration_s=max_duration_s, on_chunk=on_chunk, stop_when=RampDone(window_s))
    first, u_win, s = detection(sim, window_s)
    th = s["theta_deg"] if s["theta_deg"].ndim == 2 else s["theta_deg"][:, None]
    theta_det = np.where(first >= 0, th[np.maximum(first, 0), np.arange(th.shape[1])], np.nan)
    return sim, dict(theta_detect_deg=theta_det, detected=first >= 0, u_top_window=u_win)
