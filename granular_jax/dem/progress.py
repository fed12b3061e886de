"""A progress bar of a DEM run in simulated seconds (:class:`Progress`)."""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from .sim import Sim


class Progress:
    """A progress bar (tqdm, stderr) in simulated seconds, with theta and u_top of the first
    member: call it as ``on_chunk(sim, series_chunk)``. ``total_s``: the stages' time limits
    added up (None: open-ended); each stage restarts its time at 0 (:func:`restart`), the
    bar adds the stages up (a stage that ends early, by detection or steadiness, leaves the
    bar short of its total)."""

    def __init__(self, desc: str | None = None, total_s: float | None = None, *, disable: bool = False,
                 postfix: bool = True):
        # miniters fixed (tqdm's dynamic miniters would, after the jump of a resumed stage, wait for as
        # many simulated seconds again before the next refresh): a refresh every mininterval of wall time
        # to a terminal every second; to a log file (a background campaign) every minute, so logs stay small
        every_s = 1.0 if sys.stderr.isatty() else 60.0
        self.bar = tqdm(total=total_s, desc=desc, unit="s", disable=disable, file=sys.stderr, mininterval=every_s,
                        miniters=1e-12,
                        bar_format="{l_bar}{bar}| {n:.3f}/{total_fmt} s simulated [{elapsed}<{remaining}{postfix}]")
        self.offset, self.last, self.postfix = 0.0, 0.0, postfix and not disable

    def __call__(self, sim: Sim, ser=None) -> None:
        t = sim.time_s
        if t < self.last - 1e-12:  # a new stage began
            self.offset += self.last
        self.last = t
        self.bar.update(self.offset + t - self.bar.n)
        if self.postfix and sim.series:
            u = float(np.asarray(sim.series["u_top"][-1])[-1].reshape(-1)[0]) * sim.units.velocity
            self.bar.set_postfix(theta=f"{sim.theta_deg():.2f}", u_top=f"{u:.4f}", refresh=False)

    def close(self) -> None:
        self.bar.close()
