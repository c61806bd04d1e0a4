"""The one rule for an episodic return, wherever one enters a run; imports no torch.

The operator's `observe`, the state store, the run loop, the Trainer hook and the
selector all check a return with :func:`check_return`. It lives apart from
:mod:`torchrl_aops.selection.observations` (which re-exports it) so that the
command-line verbs that only record a return (`observe`, `retract`, `release`)
start without importing torch.
"""

from __future__ import annotations

import math
import numbers
import sys
from typing import Any

from ..errors import ArgumentError, ArgumentTypeError

__all__ = ["MAX_ABS_RETURN", "check_return"]

# Returns and OPE values are squared inside the models (scatter, standardisation): beyond this
# magnitude float64 overflows, so larger values are refused instead of poisoning the posterior.
MAX_ABS_RETURN = 1e100


def _is_tensor(value: Any) -> bool:
    """Whether `value` is a torch tensor (it can be one only once torch has been imported)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def check_return(value: Any, *, name: str = "value", of: str | None = None) -> float:
    """An episodic return as a float, or the error every door gives for it.

    The one rule for returns, applied wherever one enters a run (the selector,
    the state store, the operator's `observe`, the run loop, the Trainer hook):
    a real number (a one-element tensor or array is fine), finite, of magnitude
    at most :data:`MAX_ABS_RETURN`. A value that passes here is never refused
    later, when the log is replayed into a selector.

    Args:
        value: the return.

    Keyword Args:
        name: what the caller calls it in its message (`value`, `RETURN`).
        of: whose return it is, for the message (e.g. `"policy 3"`).

    Returns:
        The return as a Python float.

    Raises:
        TypeError: not a number.
        ValueError: nan, infinite, beyond `1e100` in magnitude, or several values.

    Examples:
        >>> check_return(-141.7)
        -141.7
        >>> check_return(1e308, of="policy 2")
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.ArgumentError: Expected `value` with magnitude at most 1e+100, got \
1e+308 for policy 2: values this large cannot be represented once squared; rescale the reward.
    """
    where = f" for {of}" if of else ""
    tensor = _is_tensor(value)
    if tensor or (hasattr(value, "size") and hasattr(value, "item")):
        size = value.numel() if tensor else value.size
        if size != 1:
            shape = tuple(getattr(value, "shape", ()))
            raise ArgumentError(
                f"Expected one return for `{name}`{where}, got {size} (shape {shape})."
            )
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(
            f"Expected `{name}` to be a real number{where}, got {type(value).__name__}."
        )
    out = float(value)
    if not math.isfinite(out):
        raise ArgumentError(
            f"Expected `{name}` to be finite, got {out}{where}; "
            "drop the episode or fix the environment's reward."
        )
    if abs(out) > MAX_ABS_RETURN:
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_RETURN:g}, got {out:g}{where}: "
            "values this large cannot be represented once squared; rescale the reward."
        )
    return out
