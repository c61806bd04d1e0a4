"""Acquisition functions: a posterior in, one score per policy out.

They never fit anything; choosing the policy to roll out is :func:`select`,
an arg-max with random tie-breaking over the finite set of policies.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from .posterior import PolicyPosterior

__all__ = [
    "AcquisitionName",
    "epsilon_greedy",
    "expected_improvement",
    "select",
    "thompson",
    "uniform",
    "upper_confidence_bound",
]

AcquisitionName = Literal["ucb", "uniform", "ei", "thompson", "epsilon_greedy"]


def upper_confidence_bound(posterior: PolicyPosterior, sqrt_beta: float = 5.0) -> torch.Tensor:
    """`mean + sqrt_beta * std` (the paper uses `sqrt_beta = 5`).

    Examples:
        >>> p = PolicyPosterior(torch.tensor([1.0, 0.0]), torch.diag(torch.tensor([0.0, 1.0])))
        >>> upper_confidence_bound(p, 2.0)
        tensor([1., 2.])
    """
    return posterior.mean + sqrt_beta * posterior.std


def expected_improvement(posterior: PolicyPosterior, best: float | None = None) -> torch.Tensor:
    """`E[max(mu_k - best, 0)]` with `best` the highest posterior mean by default.

    Examples:
        >>> p = PolicyPosterior(torch.tensor([0.0, 0.0]), torch.diag(torch.tensor([1.0, 0.0])))
        >>> expected_improvement(p).round(decimals=4)
        tensor([0.3989, 0.0000])
    """
    mean, std = posterior.mean, posterior.std
    incumbent = float(mean.max()) if best is None else float(best)
    diff = mean - incumbent
    safe = std.clamp_min(1e-300)
    z = diff / safe
    normal = torch.distributions.Normal(
        torch.zeros((), dtype=mean.dtype), torch.ones((), dtype=mean.dtype)
    )
    ei = diff * normal.cdf(z) + std * torch.exp(-0.5 * z.square()) / math.sqrt(2 * math.pi)
    return torch.where(std > 0, ei, diff.clamp_min(0.0))


def thompson(posterior: PolicyPosterior, generator: torch.Generator | None = None) -> torch.Tensor:
    """One joint sample of the policy values: its arg-max is Thompson sampling's choice."""
    return posterior.sample(1, generator).squeeze(0)


def uniform(posterior: PolicyPosterior, generator: torch.Generator | None = None) -> torch.Tensor:
    """Independent uniform scores: a uniformly random policy."""
    return torch.rand(posterior.num_policies, dtype=posterior.mean.dtype, generator=generator)


def epsilon_greedy(
    posterior: PolicyPosterior, epsilon: float = 0.1, generator: torch.Generator | None = None
) -> torch.Tensor:
    """The posterior mean with probability `1 - epsilon`, else uniform scores."""
    if float(torch.rand((), generator=generator)) < epsilon:
        return uniform(posterior, generator)
    return posterior.mean.clone()


def select(scores: torch.Tensor, generator: torch.Generator | None = None) -> int:
    """Index of the highest score, ties broken uniformly at random.

    Examples:
        >>> select(torch.tensor([0.0, 3.0, 1.0]))
        1
    """
    top = torch.nonzero(scores >= scores.max()).flatten()
    if top.numel() == 1:
        return int(top[0])
    return int(top[torch.randint(top.numel(), (1,), generator=generator)])
