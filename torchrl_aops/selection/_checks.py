"""Checks of one argument each, shared by the selection wing's public modules.

Each returns the value normalised (a float, an int, a tuple) or raises a
`TypeError` / `ValueError` naming the argument, what was expected and what was
given.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np

from ..errors import ArgumentError, ArgumentTypeError


def real(value, name: str, *, lo: float | None = None, hi: float | None = None) -> float:
    """`value` as a finite float in `[lo, hi]`."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(
            f"Expected `{name}` to be a real number, got {value!r} ({type(value).__name__})."
        )
    v = float(value)
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        bounds = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}" if lo is not None else ""
        raise ArgumentError(f"Expected a finite `{name}` {bounds}, got {value!r}.")
    return v


def integer(value, name: str, *, lo: int, hi: int | None = None) -> int:
    """`value` as an int in `[lo, hi]` (`hi=None`: no upper bound; a bool is refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ArgumentTypeError(
            f"Expected `{name}` to be an int, got {value!r} ({type(value).__name__})."
        )
    if int(value) < lo or (hi is not None and int(value) > hi):
        bounds = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ArgumentError(f"Expected `{name}` {bounds}, got {value!r}.")
    return int(value)


def boolean(value, name: str) -> bool:
    """`value` as a bool (an int is refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ArgumentTypeError(
            f"Expected `{name}` to be a bool, got {value!r} ({type(value).__name__})."
        )
    return bool(value)


def choice(value, name: str, options: Sequence[str]) -> str:
    """`value` if it is one of `options`."""
    if not isinstance(value, str) or value not in options:
        raise ArgumentError(f"Expected `{name}` in {tuple(options)}, got {value!r}.")
    return value
