"""LAMMPS as the engine of the campaigns of :mod:`granular_jax.dem.flowcurve` (``dem flow-curve /
dem angles --engine lammps``): :class:`LammpsEngine`.

The same packings (prepared by our engine), angles, durations, windows, steadiness test and
tables, the flows themselves on LAMMPS. Per packing, the ladder is one LAMMPS run
(:func:`ladder_run`: one stage per angle, highest first, each from the state of the one
above, so the contact springs carry over between angles; only the first stage starts with
fresh springs); stop ramps start from a restart file (state and springs) of a flow at the top
angle that ran until the steadiness test passed inside LAMMPS (:func:`steady_top`,
:func:`ramp_from_restart`); start ramps are :func:`~granular_jax.dem.lammps.export.export`
runs of the settled packings.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time

import numpy as np

from ...protocol import (
    DETECT_WINDOW_S,
    Protocol,
)
from ...tables import read_json
from ..errors import NotSteadyError
from ..measure import (
    steady_stats,
)
from .export import (
    export,
    EXPORT,
    SERIES,
    describe,
    header,
    stage_lines,
    steps_in,
    window_samples,
    write_run_dir,
)
from .importer import (
    import_run,
    lammps_series_si,
    read_series,
    snapshot_profiles,
    trailing_steady_series,
)
from .runner import executable, run


def ladder_run(sim, directory: str, angles_deg, st, *, keep_top: bool = False, sample_every: int = 100,
               profile_snapshots: int = 50, pair: str = "hooke", np_: int = 1, progress: bool = False) -> list[dict]:
    """One packing's descending angle ladder as one LAMMPS run in ``directory`` (stages
    ``a0``, ``a1``, ... from the highest angle; the first ``st.first_factor`` x
    ``st.duration_s``, the others ``st.duration_s``). Per stage, as
    :func:`granular_jax.dem.steady.steady_measure`: the samples after ``st.transient_fraction``
    of its time are the window (u_top statistics of
    :func:`granular_jax.dem.measure.steady_stats`), ``profile_snapshots`` snapshots over the
    window give the profiles (bins of ``st.dz``). ``keep_top``: ``top.restart`` after the
    first stage (for stop ramps). Returns per angle (descending) a dict of the statistics,
    ``profiles``, ``duration_s``, ``window_s`` and ``wall_s`` (the run's wall time / stages)."""

    angles = sorted((float(a) for a in angles_deg), reverse=True)
    sample_every = max(1, int(sample_every))
    dt_s = float(np.asarray(sim.law.dt)) * sim.units.time
    m_window = window_samples(st.window_s, sample_every, dt_s)
    lines = [f"# granular_jax -> LAMMPS: angle ladder {', '.join(f'{a:g}' for a in angles)} deg",
             *header(sim, pair)]
    stages, total = [], 0
    for j, a in enumerate(angles):
        dur = st.duration_s * (st.first_factor if j == 0 else 1.0)
        n = steps_in(sim, dur)
        first = int(math.ceil(st.transient_fraction * n))
        every = max(1, (n - first) // max(1, int(profile_snapshots))) if profile_snapshots > 0 else 0
        snap = (every, int(math.ceil(max(first, 1) / every)) * every, f"snap_a{j}", f"snapc_a{j}") if every else None
        after = ["write_restart top.restart"] if (j == 0 and keep_top) else []
        lines += stage_lines(f"a{j}", math.radians(a), 0.0, n, dt=float(np.asarray(sim.law.dt)),
                             sample_every=sample_every, m_window=m_window, snapshot=snap, after=after)
        stages.append(dict(name=f"a{j}", angle_deg=a, duration_s=dur, steps=n, snapshots=snap is not None))
        total += n
    desc = describe(sim, Protocol.constant(angles[0]), sum(x["duration_s"] for x in stages), preflow_s=0.0,
                     window_s=st.window_s, sample_every=sample_every, pair=pair, steps_run=total,
                     kind="ladder", stages=stages)
    write_run_dir(directory, sim, lines, desc)
    t0 = time.perf_counter()
    run(directory, np_, progress=progress)
    wall = time.perf_counter() - t0
    desc = read_json(os.path.join(directory, EXPORT), what="lammps ladder")
    out = []
    for x in stages:
        ts = lammps_series_si(desc, read_series(os.path.join(directory, SERIES.format(stage=x["name"]))))
        t = ts["t_s"]
        t_window = st.transient_fraction * x["duration_s"]
        i0 = int(np.searchsorted(t, t_window * (1 + 1e-12), side="left"))
        res = {k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
               for k, v in steady_stats(ts["u_top_m_s"][i0:], st.steady_tol, st.u_flow).items()}
        res.update(angle_deg=x["angle_deg"], duration_s=x["duration_s"], window_s=(float(t[i0]), float(t[-1])),
                   wall_s=wall / len(stages), profiles=None)
        if x["snapshots"]:
            res["profiles"] = snapshot_profiles(directory, desc, math.radians(x["angle_deg"]), f"snap_{x['name']}.dump",
                                        f"snapc_{x['name']}.dump", dz=st.dz)
        out.append(res)
    return out


def steady_top(sim, directory: str, theta_top: float, st, *, top_restart: str | None = None,
               sample_every: int = 100, pair: str = "hooke", np_: int = 1, progress: bool = False) -> dict:
    """The pre-flow of the stop ramps on LAMMPS, in ``directory``: from ``top_restart`` (the
    ladder's top angle) or from the settled packing flowed ``st.duration_s`` at theta_top
    (stage ``top``, as :func:`granular_jax.dem.flowcurve.packings_for_angles`), then stage
    ``preflow`` at theta_top until the steadiness test of
    :func:`granular_jax.dem.steady.flow_until_steady` passes (evaluated inside LAMMPS every
    1000 steps from trailing means over ``st.steady_window_s``; at least
    ``st.preflow_min_s``, at most ``st.preflow_s``), ``steady.restart`` at its end.
    ``st.steady_window_s = 0``: no pre-flow (u is the mean of the top stage's second half).
    Returns dict(restart, u [m/s], flowed_s, drift, drift_prev); raises
    :class:`granular_jax.dem.errors.NotSteadyError` as ours does."""
    sample_every = max(1, int(sample_every))
    dt = float(np.asarray(sim.law.dt))
    dt_s = dt * sim.units.time
    tu = sim.units.time
    kw = dict(dt=dt, sample_every=sample_every, m_window=window_samples(st.window_s, sample_every, dt_s))
    lines = [f"# granular_jax -> LAMMPS: steady flow at {theta_top:g} deg before the stop ramps",
             *header(sim, pair, read=None if top_restart is None else os.path.relpath(top_restart, directory))]
    total = 0
    if top_restart is None:
        n_top = steps_in(sim, st.duration_s)
        lines += stage_lines("top", math.radians(theta_top), 0.0, n_top, **kw)
        total += n_top
    n_pre = steps_in(sim, st.preflow_s) if st.steady_window_s else 0
    if n_pre:
        m = window_samples(st.steady_window_s, sample_every, dt_s)
        check = max(1, int(round(1000 / sample_every))) * sample_every
        steady = dict(m=m, tol=st.steady_tol, u_flow=st.u_flow / sim.units.velocity,
                      t_min=max(2 * st.steady_window_s, st.preflow_min_s) / tu * (1 - 1e-9), check=check)
        lines += stage_lines("preflow", math.radians(theta_top), 0.0, n_pre, steady=steady, **kw)
        total += n_pre
    lines += ["write_restart steady.restart"]
    desc = describe(sim, Protocol.constant(theta_top), total * dt_s, preflow_s=0.0, window_s=st.window_s,
                     sample_every=sample_every, pair=pair, steps_run=total, kind="preflow")
    write_run_dir(directory, sim, lines, desc, data=top_restart is None)
    run(directory, np_, progress=progress)
    restart = os.path.join(directory, "steady.restart")
    if not n_pre:
        name = "top" if top_restart is None else None
        u = np.nan
        if name:
            ts = lammps_series_si(desc, read_series(os.path.join(directory, SERIES.format(stage=name))))
            u = float(np.mean(ts["u_top_m_s"][len(ts["u_top_m_s"]) // 2:]))
        return dict(restart=restart, u=u, flowed_s=0.0, drift=np.nan, drift_prev=np.nan)
    ts = lammps_series_si(desc, read_series(os.path.join(directory, SERIES.format(stage="preflow"))))
    res = trailing_steady_series(ts["t_s"], ts["u_top_m_s"], st.steady_window_s, st.steady_tol, st.u_flow)
    halted = ts["t_s"][-1] < st.preflow_s * (1 - 1e-9) - sample_every * dt_s
    if not (halted or res["all_steady"]):
        raise NotSteadyError(
            f"the LAMMPS pre-flow in {directory} at {theta_top:g} deg was not steady within its limit of "
            f"{st.preflow_s:g} s: the drift of u_top between the halves of the last {st.steady_window_s:g} s is "
            f"{float(res['drift']):+.3g} (tolerance {st.steady_tol:g}), u_top {float(res['u_top_m_s']):.3g} m/s "
            f"(flowing above {st.u_flow:g}); raise the limit (--preflow) or check that the layer flows at this angle")
    return dict(restart=restart, u=float(res["u_top_m_s"]), flowed_s=float(ts["t_s"][-1]), drift=float(res["drift"]),
                drift_prev=float(res["drift_prev"]))


def ramp_from_restart(sim, directory: str, restart: str, protocol: Protocol, duration_s: float, *,
                      window_s: float = DETECT_WINDOW_S, sample_every: int = 100, pair: str = "hooke",
                      np_: int = 1, progress: bool = False) -> dict:
    """A ramp (``protocol``) from a LAMMPS restart file (state and springs), in ``directory``
    (an export directory: ``import_run`` reads it); returns import_run's result."""
    sample_every = max(1, int(sample_every))
    dt = float(np.asarray(sim.law.dt))
    dt_s = dt * sim.units.time
    p = {k: float(np.asarray(getattr(protocol, k)).reshape(-1)[0]) for k in ("theta0", "theta_dot", "u_threshold",
                                                                         "is_stop")}
    n = steps_in(sim, duration_s)
    lines = [f"# granular_jax -> LAMMPS: {protocol.columns()['protocol']} ramp from {os.path.basename(restart)}",
             *header(sim, pair, read=os.path.relpath(restart, directory)),
             *stage_lines("run", p["theta0"], p["theta_dot"] * sim.units.time, n, dt=dt, sample_every=sample_every,
                     m_window=window_samples(window_s, sample_every, dt_s),
                     detect=(p["u_threshold"] / sim.units.velocity, p["is_stop"] > 0.5))]
    desc = describe(sim, protocol, duration_s, preflow_s=0.0, window_s=window_s, sample_every=sample_every,
                     pair=pair, steps_run=n, restart=os.path.abspath(restart))
    write_run_dir(directory, sim, lines, desc, data=False)
    run(directory, np_, progress=progress)
    return import_run(directory, os.path.join(directory, "run"))


@dataclasses.dataclass(frozen=True)
class LammpsEngine:
    """LAMMPS as the engine of :func:`granular_jax.dem.flowcurve.flow_curve`,
    :func:`~granular_jax.dem.flowcurve.packings_for_angles` and
    :func:`~granular_jax.dem.flowcurve.start_stop_angles` (the interface is in
    :mod:`granular_jax.dem.flowcurve`). ``np_`` MPI ranks per run; LAMMPS runs go to ``work``
    (default ``OUT/lammps``, or a temporary directory without OUT), one directory per packing;
    ``sample_every`` [steps], ``profile_snapshots`` (per ladder stage) and ``pair`` as
    :func:`ladder_run`. Rows add ``engine`` = lammps and ``lammps_dir``."""

    np_: int = 1
    work: str | None = None
    sample_every: int = 100
    profile_snapshots: int = 50
    pair: str = "hooke"
    name = "lammps"

    def started(self, out: str | None) -> LammpsEngine:
        """This engine with its work directory fixed (LAMMPS must be installed)."""
        executable("lmp", "lammps")
        return dataclasses.replace(self, work=self.work or (os.path.join(out, "lammps") if out
                                                            else tempfile.mkdtemp(prefix="gj_lammps_")))

    def _kw(self, progress: bool) -> dict:
        return dict(sample_every=self.sample_every, pair=self.pair, np_=self.np_, progress=progress)

    def ladder(self, settled, h, angles, st, *, keep: bool = False, progress: bool = True):
        """One :func:`ladder_run` per packing; the top angle's state: ``top.restart`` paths."""
        per = []
        for i, sim in enumerate(settled):
            d = os.path.join(self.work, f"h{h:g}_p{i}", "ladder")
            per.append((d, ladder_run(sim, d, angles, st, keep_top=keep, profile_snapshots=self.profile_snapshots,
                                      **self._kw(progress))))
        out = []
        for j in range(len(angles)):
            records = [dict(res[j], window_s=res[j]["window_s"][1] - res[j]["window_s"][0],
                            extra=dict(engine="lammps", lammps_dir=d)) for d, res in per]
            out.append((per[0][1][j]["angle_deg"], records))
        return out, [os.path.join(d, "top.restart") for d, _ in per]

    def top_flow(self, settled, theta_top: float, st):
        """No state yet: :meth:`preflow` flows the settled packings at theta_top in LAMMPS."""
        return [None] * len(settled)

    def preflow(self, h, settled, top, theta_top: float, st, progress: bool = True):
        """:func:`steady_top` per packing; its ramps start from ``steady.restart``."""
        pre = [steady_top(sim, os.path.join(self.work, f"h{h:g}_p{i}", "preflow"), theta_top, st, top_restart=top[i],
                          **self._kw(progress)) for i, sim in enumerate(settled)]
        return [p["restart"] for p in pre], pre

    def ramps(self, h, kind: str, settled, starts, protocols, duration_s: float, st, progress: bool = True):
        """Start ramps: :func:`~granular_jax.dem.lammps.export.export` runs of the settled
        packings; stop ramps: :func:`ramp_from_restart` from the pre-flow's restart file."""
        out = []
        for r, i, protocol in protocols:
            d = os.path.join(self.work, f"h{h:g}_p{i}", f"{kind}_r{r:g}")
            if kind == "start":
                export(settled[i], d, protocol, duration_s, profile_snapshots=0, window_s=st.window_s,
                       sample_every=self.sample_every, pair=self.pair)
                run(d, self.np_, progress=progress)
                res = import_run(d, os.path.join(d, "run"))
            else:
                res = ramp_from_restart(settled[i], d, starts[i], protocol, duration_s, window_s=st.window_s,
                                        **self._kw(progress))
            th = res.get(f"theta_{kind}_deg")
            out.append((float("nan") if th is None else float(th), bool(res["detected"]),
                        dict(engine="lammps", lammps_dir=d)))
        return out
