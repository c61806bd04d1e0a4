"""The `(K, K)` policy distances of a state, in their own file beside the database.

`<state>.distances.<sha256>.npy`, written once per candidate set (atomically, under a
name of its content) and checked by its SHA-256 on reading; the database records the
file's name, digest and shape.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import StateCorruptError
from ..files import atomic_write_bytes

if TYPE_CHECKING:
    import torch


def write_distances(state_path: Path, distances: torch.Tensor) -> dict[str, Any]:
    """Write `distances` beside the state at `state_path`; the record of the file."""
    buf = io.BytesIO()
    np.save(buf, distances.numpy(), allow_pickle=False)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    name = f"{state_path.name}.distances.{digest[:16]}.npy"
    atomic_write_bytes(state_path.with_name(name), data)
    return {"file": name, "sha256": digest, "shape": list(distances.shape)}


def load_distances(path: Path, info: Mapping[str, Any] | None) -> torch.Tensor | None:
    """The distances that `info` records for the state at `path` (`None`: none yet)."""
    if info is None:
        return None
    file = path.with_name(info["file"])
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise StateCorruptError(
            f"The distances of selection state {path} should be in {file}, which is missing; "
            "restore it, or compute them again: `torchrl-aops select --resume` with the run's "
            "inputs does (from its cached fingerprints), or `set_distances` in Python."
        ) from None
    if hashlib.sha256(data).hexdigest() != info["sha256"]:
        raise StateCorruptError(
            f"Expected {file} to hold the distances recorded in {path} (sha256 "
            f"{info['sha256'][:12]}...), got a file with other content; restore it or compute "
            "the distances again."
        )
    array = np.load(io.BytesIO(data), allow_pickle=False)
    import torch

    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))
