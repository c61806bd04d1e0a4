"""How the state's values are written: JSON with tensors and arrays, and the clock.

torch is imported only where a tensor is made (decoding one, or a numpy array given as
one): the operator's `observe`, `retract` and `release` read and write the log without it.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import ArgumentError, ArgumentTypeError
from ...selection.returns import MAX_ABS_RETURN

if TYPE_CHECKING:
    import torch


def utc_now() -> str:
    return datetime.now(UTC).isoformat()


def is_tensor(value: Any) -> bool:
    """Whether `value` is a torch tensor (it can be one only once torch has been imported)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def encode(value: Any) -> Any:
    """Make tensors, arrays and numpy scalars JSON-compatible (reversible by `decode`)."""
    if is_tensor(value):
        t = value.detach().cpu()
        return {
            "__tensor__": t.tolist(),
            "dtype": str(t.dtype).removeprefix("torch."),
            "shape": list(t.shape),
        }
    if isinstance(value, np.ndarray):
        import torch

        return encode(torch.from_numpy(np.ascontiguousarray(value)))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ArgumentTypeError(
        "Expected JSON-compatible state (numbers, strings, lists, dicts, tensors), got "
        f"{type(value).__name__}."
    )


def decode(value: Any) -> Any:
    if isinstance(value, dict):
        if "__tensor__" in value:
            import torch

            dtype = getattr(torch, value["dtype"])
            return torch.tensor(value["__tensor__"], dtype=dtype).reshape(value["shape"])
        return {k: decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode(v) for v in value]
    return value


def optional_float(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if is_tensor(value):
        value = value.item()
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(
            f"Expected `{name}` to be a number or None, got {type(value).__name__}."
        ) from err
    if not math.isfinite(out):
        raise ArgumentError(f"Expected `{name}` to be finite, got {out}.")
    if abs(out) > MAX_ABS_RETURN:  # what a selector built from the store would refuse
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_RETURN:g}, got {out:g}."
        )
    return out


def float64_tensor(values: Any) -> torch.Tensor:
    """`values` (a tensor, an array or nested lists) as a float64 tensor."""
    import torch

    return torch.as_tensor(np.asarray(values, dtype=np.float64))


def dumps(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"))
