"""The one weight hash and weight signature of the package.

:func:`policy_weights_hash` identifies a checkpoint's policy (candidate ids,
FQE and fingerprint caches); :func:`weights_signature` says whether two
policies share an architecture (names, shapes, dtypes), so a rollout worker
built for one can load the other's weights.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import torch

from ..errors import ArgumentTypeError

__all__ = ["policy_weights_hash", "weights_signature"]


def _state(obj: torch.nn.Module | Mapping[str, object]) -> Mapping[str, object]:
    if isinstance(obj, torch.nn.Module):
        return obj.state_dict()
    if isinstance(obj, Mapping):
        return obj
    raise ArgumentTypeError(
        f"Expected an nn.Module or a state dict (mapping of names to tensors), got "
        f"{type(obj).__name__}."
    )


def policy_weights_hash(weights: torch.nn.Module | Mapping[str, object]) -> str:
    """SHA-256 of a policy's weights: keys, dtypes, shapes and raw bytes, in key order.

    Args:
        weights: a state dict (mapping from name to tensor), or a module. A
            module's digest also covers its class and structure (`repr`), so two
            architectures with equal tensors differ; a state dict's covers the
            tensors only, whatever file format they came from. Non-tensor
            entries are ignored.

    Returns:
        The 64-character hex digest.

    Examples:
        >>> import torch
        >>> a = policy_weights_hash({"w": torch.zeros(2)})
        >>> a == policy_weights_hash({"w": torch.zeros(2)})
        True
        >>> a == policy_weights_hash({"w": torch.ones(2)})
        False
        >>> lin = torch.nn.Linear(2, 1)
        >>> policy_weights_hash(lin) == policy_weights_hash(lin.state_dict())
        False
    """
    state = _state(weights)
    digest = hashlib.sha256()
    if isinstance(weights, torch.nn.Module):
        digest.update(f"{type(weights).__qualname__}|{weights!r}|".encode())
    for key in sorted(state):
        value = state[key]
        if not isinstance(value, torch.Tensor):
            continue
        tensor = value.detach().to("cpu").contiguous().reshape(-1)
        digest.update(key.encode())
        digest.update(f"|{tensor.dtype}|{tuple(value.shape)}|".encode())
        digest.update(bytes(tensor.view(torch.uint8).numpy()))
    return digest.hexdigest()


def weights_signature(
    weights: torch.nn.Module | Mapping[str, object],
) -> tuple[tuple[str, tuple[int, ...], torch.dtype], ...]:
    """Names, shapes and dtypes of a policy's tensors: equal for policies of one architecture.

    Examples:
        >>> import torch
        >>> weights_signature(torch.nn.Linear(2, 1))
        (('weight', (1, 2), torch.float32), ('bias', (1,), torch.float32))
    """
    state = _state(weights)
    return tuple(
        (k, tuple(v.shape), v.dtype) for k, v in state.items() if isinstance(v, torch.Tensor)
    )
