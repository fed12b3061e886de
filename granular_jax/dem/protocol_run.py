"""The stage driver of ``granular-jax dem run``: one protocol from a packing (:func:`run_protocol`).

Stages: ``preflow`` (stop ramps: steady flow at the start angle), ``ramp`` (start / stop,
until detection) or ``steady`` (a constant angle, the window its second half); each stage
starts at t = 0 and runs by simulated time, and a checkpoint taken in any stage resumes it
bit for bit.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..protocol import DETECT_WINDOW_S, Protocol
from .batch import stack_members
from .driver import advance, restart
from .measure import STEADY_TOL, U_FLOW
from .ramps import RampDone, detection
from .series import series_si
from .sim import Sim
from .steady import flow_until_steady, steady_measure


def _run_stages(protocol: Protocol, preflow_s: float = 0.0) -> list[str]:
    """The stages of a run: ``steady`` for a constant angle; ``ramp`` for a start or stop
    ramp, which a stop ramp with preflow_s > 0 precedes by ``preflow`` (steady flow at its
    start angle for preflow_s)."""
    kind = protocol.columns()["protocol"]
    if kind == "steady":
        return ["steady"]
    return (["preflow"] if kind == "stop" and preflow_s > 0 else []) + ["ramp"]


def _per_member(sim: Sim, x):
    """A per-member statistic as result.json holds it: a float, or a list for a batch."""
    x = np.atleast_1d(np.asarray(x, float))
    return [float(v) for v in x] if sim.batched else float(x[0])


def run_protocol(sim: Sim, protocol: Protocol, duration_s: float, *, preflow_s: float = 0.0,
                 steady_window_s: float = 0.0, preflow_min_s: float = 0.0, window_s: float = DETECT_WINDOW_S,
                 steady_tol=STEADY_TOL, u_flow=U_FLOW, resume: dict | None = None,
                 on_chunk: Callable | None = None) -> tuple[Sim, dict]:
    """Run one DEM protocol from a packing, stage by stage (:func:`_run_stages`); each stage
    starts at t = 0 and runs by simulated time.

    - ``preflow`` (stop ramps): flow at the ramp's start angle until it is steady
      (:func:`flow_until_steady`: the steadiness test of steady runs on the trailing
      ``steady_window_s``, and at least ``preflow_min_s``), at most ``preflow_s``: past that
      it raises :class:`NotSteadyError` (never a ramp from an unsteady flow).
      ``steady_window_s = 0``: no test, flow for exactly ``preflow_s`` (the old stage);
    - ``ramp`` (start / stop): at most ``duration_s``, until detected
      (:func:`granular_jax.protocol.first_detection` over ``window_s``) or past
      :data:`granular_jax.protocol.THETA_LIMIT_DEG`;
    - ``steady`` (a constant angle): ``duration_s``, the window its second half
      (:func:`steady_measure`).

    ``on_chunk(sim, series_chunk)`` after every good chunk (progress, snapshots, checkpoints:
    :func:`granular_jax.dem.files.save_checkpoint` saves ``sim`` with its stage ``sim.stage``,
    series and running profile sums). ``resume`` = dict(stage, series, sums) of such a
    checkpoint (:func:`granular_jax.dem.files.load_checkpoint`, ``sim`` loaded from it exactly)
    continues the run bit for bit. A blow-up raises :class:`BlowUpError` with ``sim`` at
    the last good chunk (a checkpoint of it is a consistent state).

    Returns the result: the steady statistics and ``profiles`` (steady), or
    theta_start_deg / theta_stop_deg (None if not detected), ``detected`` and
    ``t_detect_s`` (ramps); after a preflow ``ramp_start_u_top_m_s`` (the mean u_top over
    the trailing steadiness window the ramp started from; without the test: over the
    preflow's second half), ``preflow_s_used`` (how long it flowed) and ``preflow_drift``;
    ``simulated_s`` (of the last stage), ``n_reallocations``, ``stages``; as (sim, result),
    the Sim holding the last stage's series (:func:`series_si`).
    """
    stages = _run_stages(protocol, preflow_s)
    first = 0 if resume is None else int(resume["stage"])
    out = {}
    for i in range(first, len(stages)):
        name = stages[i]
        stage_protocol = protocol.at_start() if name == "preflow" else protocol
        if sim.batched:  # one protocol for every member of an ensemble
            stage_protocol = stack_members([stage_protocol] * int(np.asarray(sim.state.step).shape[0]))
        resumed = resume is not None and i == first
        if resumed:
            sim = sim.replace(protocol=stage_protocol, series=resume["series"], stage=i)
        else:
            sim = restart(sim, stage_protocol).replace(stage=i)
        dur = preflow_s if name == "preflow" else duration_s
        remaining = max(0.0, dur - sim.time_s)
        if name == "preflow" and steady_window_s > 0:
            sim, pre = flow_until_steady(sim, preflow_s, window_s=steady_window_s, steady_tol=steady_tol, u_flow=u_flow,
                                    min_s=preflow_min_s, on_chunk=on_chunk, what="the pre-flow of the stop ramp")
            out.update(ramp_start_u_top_m_s=_per_member(sim, pre["u_top_m_s"]), preflow_s_used=sim.time_s,
                       preflow_drift=_per_member(sim, pre["drift"]), preflow_window_s=steady_window_s)
            continue
        if name == "steady":
            sim, res = steady_measure(sim, remaining, window_start_s=0.5 * dur, steady_tol=steady_tol, u_flow=u_flow,
                                 sums=resume.get("sums") if resumed else None, on_chunk=on_chunk)
            out.update({k: v for k, v in res.items() if k != "sums"})
        elif remaining > 0:
            sim = advance(sim, duration_s=remaining, on_chunk=on_chunk,
                          stop_when=RampDone(window_s) if name == "ramp" else None)
        if name == "preflow":  # fixed duration (steady_window_s = 0)
            u = series_si(sim)["u_top_m_s"]
            out.update(ramp_start_u_top_m_s=_per_member(sim, np.mean(u[len(u) // 2:], axis=0)),
                       preflow_s_used=sim.time_s)
    ss = series_si(sim)
    if stages[-1] == "ramp":
        det, _, _ = detection(sim, window_s)
        th, t = (ss[k] if sim.batched else ss[k][:, None] for k in ("theta_deg", "t_s"))
        theta = [float(th[f, i]) if f >= 0 else None for i, f in enumerate(det)]
        t_det = [float(t[f, i]) if f >= 0 else None for i, f in enumerate(det)]
        one = (lambda x: x) if sim.batched else (lambda x: x[0])  # noqa: E731
        out[f"theta_{protocol.columns()['protocol']}_deg"] = one(theta)
        out["detected"] = one([f >= 0 for f in det.tolist()])
        out["t_detect_s"] = one(t_det)
    out["simulated_s"] = float(np.asarray(ss["t_s"][-1]).reshape(-1)[0])
    out["n_reallocations"] = sim.n_realloc
    out["stages"] = stages
    return sim, out
