"""Checks of scalar arguments, shared by every subpackage (it imports nothing of the package,
so the one-way data flow of the layout holds).

Each returns the value converted (``int`` or ``float``) or raises ValueError naming the
argument and showing what was given: ``None``, a string, a bool, NaN or infinity get the
same message as a number out of range, never a TypeError from ``int(None)``.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

__all__ = ["check_integer", "check_number", "check_positive"]


def check_integer(value, name: str, minimum: int = 1, note: str = "") -> int:
    """``value`` as an ``int >= minimum`` (an integral float such as ``3.0`` passes; a bool
    does not); ``note`` is appended to the message (e.g. ``" (QP tracker steps)"``)."""
    ok = isinstance(value, (Integral, Real)) and not isinstance(value, bool)
    if ok:
        try:
            ok = int(value) == value and value >= minimum
        except (OverflowError, ValueError):  # inf, NaN
            ok = False
    if not ok:
        raise ValueError(f"{name} must be an integer >= {minimum}{note}, got {value!r}")
    return int(value)


def _as_float(value) -> float:
    """``float(value)``, or NaN for what is not a real number (a bool, a string, None, an
    array of more than one element)."""
    if isinstance(value, (bool, str, bytes)):
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def check_number(value, name: str) -> float:
    """``value`` as a finite ``float`` (a bool or a string is refused)."""
    out = _as_float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return out


def check_positive(value, name: str, unit: str = "", *, allow_zero: bool = False, note: str = "") -> float:
    """``value`` as a finite ``float > 0`` (``>= 0`` with ``allow_zero``); ``unit`` (e.g.
    ``"s"``) and ``note`` (why the bound) are shown in the message."""
    out = _as_float(value)
    if not (math.isfinite(out) and (out >= 0.0 if allow_zero else out > 0.0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}{f' [{unit}]' if unit else ''}{note}, got {value!r}")
    return out
