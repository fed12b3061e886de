"""Input validation shared by the Python API and the CLI.

Every check raises ``ValueError`` with one line that names the parameter, the allowed
range and the value received; the CLI turns it into exit status 2.

The checks also work on traced values (inside ``jax.jit`` / ``jax.vmap`` / ``jax.grad``),
where Python cannot see the numbers: each check *returns* its value, and a traced value
comes back wrapped with :func:`equinox.error_if`, which raises at run time with the same
one-line message (the value itself is not known when the message is made). The check only
fires if the returned value is used, so callers write ``h = check_positive("h", h, "m")``
and compute with the returned ``h``. At run time the error's message contains that line;
its type is ``equinox.EquinoxRuntimeError`` under ``equinox.filter_jit`` or eager vmap/grad,
and under ``jax.jit`` whatever jax makes of a failed callback: ``jax.errors.JaxRuntimeError``
(a ``RuntimeError``) on the first call, ``ValueError`` on later cached calls with jax 0.10.
``EQX_ON_ERROR=nan`` turns these run-time errors into NaNs, ``EQX_ON_ERROR=off`` removes them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def _traced(value) -> bool:
    """True for values inside jit/vmap/grad: their numbers are checked at run time."""
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(value))


def _values(value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"expected numbers, got {value!r}") from None
    return np.atleast_1d(arr)


def _fmt(value) -> str:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        return f"{arr[0]:g}"
    return "[" + ", ".join(f"{v:g}" for v in arr[:6]) + (", ...]" if arr.size > 6 else "]")


def _unit(unit: str) -> str:
    return f" {unit}" if unit else ""


def _traced_check(name: str, value, bad, requirement: str):
    """``value`` with a run-time check: non-finite elements or ``bad(value)`` raise
    "<name> must be finite" / "<name> <requirement>" (a traced value: no number shown)."""
    v = jnp.asarray(value)
    if not jnp.issubdtype(v.dtype, jnp.inexact):
        v = v.astype(float)  # compare in floating point (strict dtype promotion)
    nonfinite = ~jnp.isfinite(v)
    pred = nonfinite if bad is None else nonfinite | bad(v)
    suffix = " (a traced value, inside jit/vmap/grad)"
    msgs = [f"{name} {requirement}{suffix}", f"{name} must be finite{suffix}"]
    # under vmap the message of the largest index over the batch is shown: non-finite first
    return eqx.branched_error_if(value, pred, jnp.where(nonfinite, 1, 0), msgs)


def check_finite(name: str, value):
    """Return ``value``; raise unless every element is a finite number."""
    if _traced(value):
        return _traced_check(name, value, None, "must be finite")
    try:
        arr = _values(value)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if arr.size == 0:
        raise ValueError(f"{name} has no values")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {_fmt(arr)}")
    return value


def check_positive(name: str, value, unit: str = ""):
    """Return ``value``; raise unless every element is finite and > 0."""
    if _traced(value):
        return _traced_check(name, value, lambda v: v <= 0, f"must be > 0{_unit(unit)}")
    check_finite(name, value)
    arr = _values(value)
    if np.any(arr <= 0):
        bad = arr[arr <= 0][0]
        raise ValueError(f"{name} must be > 0{_unit(unit)}, got {bad:g}")
    return value


def check_nonnegative(name: str, value, unit: str = ""):
    """Return ``value``; raise unless every element is finite and >= 0."""
    if _traced(value):
        return _traced_check(name, value, lambda v: v < 0, f"must be >= 0{_unit(unit)}")
    check_finite(name, value)
    arr = _values(value)
    if np.any(arr < 0):
        bad = arr[arr < 0][0]
        raise ValueError(f"{name} must be >= 0{_unit(unit)}, got {bad:g}")
    return value


def check_range(name: str, value, lo: float, hi: float, unit: str = "", *, open_: bool = True, why: str = ""):
    """Return ``value``; raise unless lo < value < hi (or lo <= value <= hi with ``open_=False``);
    ``why``: the reason of the range, shown in parentheses after it."""
    lb, rb = ("(", ")") if open_ else ("[", "]")
    requirement = f"must be in {lb}{lo:g}, {hi:g}{rb}{_unit(unit)}" + (f" ({why})" if why else "")
    if _traced(value):
        bad = (lambda v: (v <= lo) | (v >= hi)) if open_ else (lambda v: (v < lo) | (v > hi))
        return _traced_check(name, value, bad, requirement)
    check_finite(name, value)
    arr = _values(value)
    bad = (arr <= lo) | (arr >= hi) if open_ else (arr < lo) | (arr > hi)
    if np.any(bad):
        raise ValueError(f"{name} {requirement}, got {arr[bad][0]:g}")
    return value


def check_bounds(name: str, value, lo: float | None, hi: float | None, unit: str = "", why: str = "", *,
                 floor: str | None = "positive", lo_open: bool = False, hi_open: bool = False):
    """Return ``value``; raise unless it lies in a documented physical range.

    ``floor`` ("positive": > 0, "nonnegative": >= 0, None) is checked first with the plain message
    of :func:`check_positive` / :func:`check_nonnegative` ("beta must be > 0, got -1"); then
    ``lo`` and ``hi`` (None: unbounded; closed unless ``lo_open`` / ``hi_open``), whose messages
    carry ``why``, the physical reason of the bound ("beta must be <= 10 (...), got 1000").
    Traced values get the same checks at run time (:func:`_traced_check`)."""
    u, reason = _unit(unit), f" ({why})" if why else ""
    tests = []  # (bad(v) for arrays, requirement)
    if floor == "positive":
        tests.append((lambda v: v <= 0, f"must be > 0{u}"))
    elif floor == "nonnegative":
        tests.append((lambda v: v < 0, f"must be >= 0{u}"))
    if lo is not None:
        tests.append(((lambda v: v <= lo) if lo_open else (lambda v: v < lo),
                      f"must be {'>' if lo_open else '>='} {lo:g}{u}{reason}"))
    if hi is not None:
        tests.append(((lambda v: v >= hi) if hi_open else (lambda v: v > hi),
                      f"must be {'<' if hi_open else '<='} {hi:g}{u}{reason}"))
    if _traced(value):
        v = jnp.asarray(value)
        if not jnp.issubdtype(v.dtype, jnp.inexact):
            v = v.astype(float)
        nonfinite = ~jnp.isfinite(v)
        suffix = " (a traced value, inside jit/vmap/grad)"
        pred, index = nonfinite, jnp.zeros(v.shape, int)
        for k, (bad, _) in enumerate(tests):
            b = bad(v) & ~nonfinite & ~pred
            index = jnp.where(b, k + 1, index)
            pred = pred | b
        index = jnp.where(nonfinite, 0, index)
        msgs = [f"{name} must be finite{suffix}"] + [f"{name} {req}{suffix}" for _, req in tests]
        return eqx.branched_error_if(value, pred, index, msgs)
    check_finite(name, value)
    arr = _values(value)
    for bad, req in tests:
        mask = bad(arr)
        if np.any(mask):
            raise ValueError(f"{name} {req}, got {arr[mask][0]:g}")
    return value


def parse_numbers(name: str, text: str) -> list[float]:
    """Parse ``"10,20,30"`` or an inclusive range ``"10:150:10"`` (start:stop:step).

    Raises ``ValueError`` naming ``name`` when the text is not numbers or the range is empty.
    """
    text = str(text).strip()
    if not text:
        raise ValueError(f"{name}: no values given")
    if ":" in text:
        parts = text.split(":")
        if len(parts) not in (2, 3):
            raise ValueError(f"{name}: a range is start:stop[:step], got {text!r}")
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{name}: not a number in range {text!r}") from None
        start, stop = nums[0], nums[1]
        step = nums[2] if len(nums) == 3 else 1.0
        if not all(math.isfinite(v) for v in nums):
            raise ValueError(f"{name}: range {text!r} must be finite")
        if step <= 0:
            raise ValueError(f"{name}: range step must be > 0, got {step:g}")
        count = math.floor((stop - start) / step + 1e-9) + 1
        if count <= 0:
            raise ValueError(f"{name}: range {text!r} has no values")
        if count > 100000:
            raise ValueError(f"{name}: range {text!r} has {count} values (at most 100000)")
        return [start + i * step for i in range(count)]
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"{name}: empty entry in {text!r}")
        try:
            v = float(part)
        except ValueError:
            raise ValueError(f"{name}: {part!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{name}: {part!r} is not finite")
        out.append(v)
    return out


def check_choice(name: str, value: str, choices: Iterable[str]) -> str:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    return value
