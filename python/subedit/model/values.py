"""Checks of plain values that several layers share (JSON-like numbers from manifests and arguments)."""

from __future__ import annotations

import math

import numpy as np


def is_int(value) -> bool:
    """A JSON integer (``bool`` is an ``int`` subclass in Python but not a number here)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value) -> bool:
    """A finite JSON number (not a bool; an integer too large for a float is not finite)."""
    if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False
