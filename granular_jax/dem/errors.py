"""The errors of a DEM run: :class:`BlowUpError` (NaN/inf or grains leaving the box) and
:class:`NotSteadyError` (a flow that must be steady before a ramp was not within its limit)."""

from __future__ import annotations


class BlowUpError(RuntimeError):
    """The simulation produced NaN/inf or lost grains; the message names the likely cause and
    ``sim`` is the last good state (None where the raiser had none)."""

    def __init__(self, message: str, sim=None):
        super().__init__(message)
        self.sim = sim


class NotSteadyError(RuntimeError):
    """A flow that must be steady (the preparation of a ramp) did not pass the steadiness
    test within its time limit; the message names the limit and the last drift, ``sim`` is
    the state at the limit."""

    def __init__(self, message: str, sim=None):
        super().__init__(message)
        self.sim = sim
