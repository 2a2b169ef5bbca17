"""Option validation shared by every env and config: one clear ``ValueError`` per bad value."""

from __future__ import annotations

import math
from typing import Iterable

__all__ = ["check_range", "check_choice"]


def check_range(name: str, value, lo=None, hi=None, integer: bool = False):
    """Return ``value`` if it is a finite number (an integer if ``integer``) in ``[lo, hi]``; else raise.

    ``bool`` is refused (``True`` is not a number of metres).
    """
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and integer:
        ok = float(value).is_integer()
    if ok and lo is not None:
        ok = value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        bounds = f" in [{lo}, {hi}]" if lo is not None or hi is not None else ""
        raise ValueError(f"{name} must be a finite {'integer' if integer else 'number'}{bounds}, got {value!r}")
    return value


def check_choice(name: str, value, known: Iterable):
    """Return ``value`` if it is one of ``known``; else raise naming the known values."""
    known = list(known)
    if value not in known:
        raise ValueError(f"unknown {name} {value!r}; known: {sorted(known)}")
    return value
