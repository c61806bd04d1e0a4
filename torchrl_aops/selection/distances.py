"""Policy distances from fingerprints: the actions policies take on shared states.

The A-OPS kernel is a function of a `(K, K)` distance matrix between candidate
policies. Two policies are close when they act alike on the same states drawn
from the offline data: the distance is the mean, over the `S` states, of the
Euclidean distance between their actions (continuous actions) or of the
indicator that the actions differ (Hamming, discrete actions).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from ..errors import ArgumentError, ArgumentTypeError

Metric = Literal["auto", "euclidean", "hamming"]

__all__ = ["action_distances", "as_distance_matrix"]


def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, (list, tuple)):
        try:
            return torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as err:
            raise ArgumentTypeError(
                f"Expected `{name}` to be a tensor or array, got {type(x).__name__}."
            ) from err
    raise ArgumentTypeError(f"Expected `{name}` to be a tensor or array, got {type(x).__name__}.")


def action_distances(
    actions,
    *,
    metric: Metric = "auto",
    scale: torch.Tensor | None = None,
    chunk_size: int = 64,
) -> torch.Tensor:
    """Mean distance between the actions of every pair of policies.

    Args:
        actions: `(K, S, *action_shape)` actions of K policies on the same S
            states (tensor or array). Integer or boolean actions are discrete.
        metric: `"euclidean"` (mean over states of the L2 distance between
            action vectors), `"hamming"` (fraction of states where the actions
            differ), or `"auto"`: Hamming for integer/boolean actions, else
            Euclidean.
        scale: optional per-dimension action scale `(*action_shape)`; continuous
            actions are divided by it first (the paper normalised robot actions
            by the dataset's action range this way).
        chunk_size: policies per block when computing the pairwise matrix, to
            bound memory at `chunk_size * K * S * action_dim` elements.

    Returns:
        A symmetric `(K, K)` float64 tensor with a zero diagonal.

    Examples:
        >>> import torch
        >>> a = torch.tensor([[[0.0], [0.0]], [[3.0], [1.0]]])  # K=2, S=2, 1-d
        >>> action_distances(a)
        tensor([[0., 2.],
                [2., 0.]], dtype=torch.float64)
        >>> action_distances(torch.tensor([[0, 1, 2], [0, 2, 2]]))
        tensor([[0.0000, 0.3333],
                [0.3333, 0.0000]], dtype=torch.float64)
    """
    a = _as_tensor(actions, "actions")
    if a.ndim < 2:
        raise ArgumentError(
            "Expected `actions` of shape (K, S, *action_shape), "
            f"got a tensor with shape {tuple(a.shape)}."
        )
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ArgumentError(
            "Expected `actions` with at least one policy and one state, got shape "
            f"{tuple(a.shape)}."
        )
    discrete = not (a.is_floating_point() or a.is_complex())
    if metric == "auto":
        metric = "hamming" if discrete else "euclidean"
    if metric not in ("euclidean", "hamming"):
        raise ArgumentError(
            f"Expected `metric` in ('auto', 'euclidean', 'hamming'), got {metric!r}."
        )
    if a.is_floating_point() and not bool(torch.isfinite(a).all()):
        bad = (~torch.isfinite(a)).flatten(1).any(1).nonzero().flatten().tolist()
        raise ArgumentError(
            f"Expected finite `actions`, got nan or inf for policies {bad}; "
            "check those policies' outputs."
        )
    k, s = a.shape[:2]
    flat = a.reshape(k, s, -1)
    out = torch.zeros(k, k, dtype=torch.float64)
    if metric == "hamming":
        for i in range(0, k, chunk_size):
            block = flat[i : i + chunk_size, None]  # (c, 1, S, D)
            diff = (block != flat[None]).any(-1)  # (c, K, S)
            out[i : i + chunk_size] = diff.double().mean(-1)
        return out
    x = flat.double()
    if scale is not None:
        sc = _as_tensor(scale, "scale").double().reshape(-1)
        if sc.numel() != x.shape[-1] or not bool((sc > 0).all()):
            raise ArgumentError(
                f"Expected `scale` to hold {x.shape[-1]} positive values, got {sc.tolist()}."
            )
        x = x / sc
    for i in range(0, k, chunk_size):
        block = x[i : i + chunk_size, None]  # (c, 1, S, D)
        out[i : i + chunk_size] = (block - x[None]).pow(2).sum(-1).sqrt().mean(-1)
    out = 0.5 * (out + out.T)
    out.fill_diagonal_(0.0)
    return out


def as_distance_matrix(distances, *, name: str = "distances") -> torch.Tensor:
    """Validate a `(K, K)` policy-distance matrix and return it as float64.

    Raises:
        ValueError: not square, not finite, negative, asymmetric, or a non-zero
            diagonal.
        TypeError: not a tensor or array.
    """
    d = _as_tensor(distances, name)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ArgumentError(
            f"Expected `{name}` to be a square (K, K) matrix, got shape {tuple(d.shape)}."
        )
    if d.shape[0] == 0:
        raise ArgumentError(
            f"Expected `{name}` to hold at least one policy, got shape {tuple(d.shape)}."
        )
    d = d.to(torch.float64)
    if not bool(torch.isfinite(d).all()):
        raise ArgumentError(f"Expected `{name}` to be finite, got nan or inf entries.")
    if bool((d < 0).any()):
        i, j = (d < 0).nonzero()[0].tolist()
        raise ArgumentError(
            f"Expected `{name}` to be non-negative, got {d[i, j].item():.4g} at ({i}, {j})."
        )
    tol = 1e-6 * max(1.0, float(d.abs().max()))
    asym = (d - d.T).abs()
    if bool((asym > tol).any()):
        i, j = divmod(int(asym.argmax()), d.shape[0])
        raise ArgumentError(
            f"Expected `{name}` to be symmetric, got {d[i, j].item():.6g} at ({i}, {j}) "
            f"but {d[j, i].item():.6g} at ({j}, {i})."
        )
    if bool((d.diagonal().abs() > tol).any()):
        raise ArgumentError(
            f"Expected `{name}` to have a zero diagonal, got {d.diagonal().max().item():.4g}."
        )
    d = 0.5 * (d + d.T)
    d.fill_diagonal_(0.0)
    return d
