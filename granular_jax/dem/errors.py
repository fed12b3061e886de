"""The errors of a DEM run: :class:`BlowUpError` (NaN/inf or grains leaving the box) and
:class:`NotSteadyError` (a flow that must be steady before a ramp was not within its limit)."""

from __future__ import annotations


class BlowUpError(RuntimeError):
    """The simulation produced NaN/inf or lost grains; the message names the likely cause."""


class NotSteadyError(RuntimeError):
    """A flow that must be steady (the preparation of a ramp) did not pass the steadiness
    test within its time limit; the message names the limit and the last drift."""
