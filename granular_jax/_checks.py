"""Input validation shared by the Python API and the CLI.

Every check raises ``ValueError`` with one line that names the parameter, the allowed
range and the value received; the CLI turns it into exit status 2.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import jax
import numpy as np


def _traced(value) -> bool:
    """Values inside jit/vmap cannot be checked in Python; they are checked at the API."""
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


def check_finite(name: str, value) -> None:
    if _traced(value):
        return
    try:
        arr = _values(value)
    except ValueError:
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if arr.size == 0:
        raise ValueError(f"{name} has no values")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {_fmt(arr)}")


def check_positive(name: str, value, unit: str = "") -> None:
    """Raise unless every element of ``value`` is finite and > 0."""
    if _traced(value):
        return
    check_finite(name, value)
    arr = _values(value)
    if np.any(arr <= 0):
        bad = arr[arr <= 0][0]
        raise ValueError(f"{name} must be > 0{(' ' + unit) if unit else ''}, got {bad:g}")


def check_nonnegative(name: str, value, unit: str = "") -> None:
    if _traced(value):
        return
    check_finite(name, value)
    arr = _values(value)
    if np.any(arr < 0):
        bad = arr[arr < 0][0]
        raise ValueError(f"{name} must be >= 0{(' ' + unit) if unit else ''}, got {bad:g}")


def check_range(name: str, value, lo: float, hi: float, unit: str = "", *, open_: bool = True) -> None:
    """Raise unless lo < value < hi (or lo <= value <= hi with ``open_=False``)."""
    if _traced(value):
        return
    check_finite(name, value)
    arr = _values(value)
    bad = (arr <= lo) | (arr >= hi) if open_ else (arr < lo) | (arr > hi)
    if np.any(bad):
        lb, rb = ("(", ")") if open_ else ("[", "]")
        raise ValueError(
            f"{name} must be in {lb}{lo:g}, {hi:g}{rb}{(' ' + unit) if unit else ''}, got {arr[bad][0]:g}"
        )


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


def check_choice(name: str, value: str, choices: Iterable[str]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
