"""A stack of independent MLP critics evaluated with batched matrix products.

Private helper of :mod:`torchrl_aops.offline.fqe`. `C` critics share an architecture;
their parameters are stacked along a leading dimension, so one `torch.matmul`
/ `torch.baddbmm` per layer evaluates all of them, and the gradient of the sum
of their losses gives each critic exactly its own gradient.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["critic_features", "critic_forward", "init_member_params", "param_names"]


def param_names(num_layers: int) -> list[str]:
    """Names of the stacked parameters: `weight_0, bias_0, ..., weight_L, bias_L`."""
    names = []
    for i in range(num_layers):
        names += [f"weight_{i}", f"bias_{i}"]
    return names


def init_member_params(
    in_features: int,
    hidden_sizes: Sequence[int],
    out_features: int,
    *,
    seed: int,
    output_bias: float,
) -> dict[str, torch.Tensor]:
    """Initial parameters of one critic, drawn from a generator seeded by `seed` only.

    Hidden layers use PyTorch's `nn.Linear` default (uniform in
    `±1/sqrt(fan_in)`); the last layer starts small (`±3e-3`) with its bias set
    to `output_bias`, so every critic starts close to a constant value.

    Returns:
        A dict name -> tensor; `weight_i` has shape `(fan_in, fan_out)` and
        `bias_i` has shape `(1, fan_out)`.
    """
    gen = torch.Generator().manual_seed(int(seed))
    sizes = [in_features, *hidden_sizes, out_features]
    params = {}
    last = len(sizes) - 2
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        bound = 3e-3 if i == last else 1.0 / math.sqrt(fan_in)
        w = (torch.rand(fan_in, fan_out, generator=gen) * 2 - 1) * bound
        b = (torch.rand(1, fan_out, generator=gen) * 2 - 1) * bound
        if i == last:
            b = torch.full((1, fan_out), float(output_bias))
        params[f"weight_{i}"] = w
        params[f"bias_{i}"] = b
    return params


def critic_forward(params: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Evaluate `C` stacked ReLU MLPs.

    Args:
        params: `[weight_0, bias_0, ...]` with `weight_i` of shape
            `(C, fan_in, fan_out)` and `bias_i` of shape `(C, 1, fan_out)`.
        x: inputs, either shared by all critics, `(n, in_features)`, or one set
            per critic, `(C, n, in_features)`.

    Returns:
        `(C, n, out_features)` outputs.
    """
    h = x
    num_layers = len(params) // 2
    for i in range(num_layers):
        h = _affine(h, params[2 * i], params[2 * i + 1])
        if i < num_layers - 1:
            h = h.relu_()  # in place: the affine map's backward does not need its output
    return h


def _affine(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`h @ w + b` for `C` stacked layers in one fused `baddbmm` (shared `h` is broadcast)."""
    if h.dim() == 2:
        h = h.expand(w.shape[0], *h.shape)
    return torch.baddbmm(b, h, w)


def critic_features(params: Sequence[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Last hidden layer of `C` stacked MLPs, `(C, n, H)` (the input if there is none)."""
    h = x
    num_hidden = len(params) // 2 - 1
    for i in range(num_hidden):
        h = _affine(h, params[2 * i], params[2 * i + 1]).relu_()
    return h
