"""Acquisition functions: a posterior in, one score per policy out.

They never fit anything; choosing the policy to roll out is :func:`select`,
an arg-max with random tie-breaking over the finite set of policies.
:data:`ACQUISITIONS` is the one registry of the names a selector accepts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch

from .posterior import PolicyPosterior

__all__ = [
    "ACQUISITIONS",
    "Acquisition",
    "AcquisitionName",
    "acquisition_scores",
    "check_acquisition",
    "epsilon_greedy",
    "expected_improvement",
    "select",
    "thompson",
    "uniform",
    "upper_confidence_bound",
]

# For type checkers; equal to tuple(ACQUISITIONS) (tested).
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


@dataclass(frozen=True)
class Acquisition:
    """One registered acquisition.

    Attributes:
        scores: `(posterior, *, sqrt_beta, epsilon, generator) -> (K,)` scores.
        conditions_on_pending: whether a batch (or pending rollouts) is
            conditioned on by "kriging believer" (fantasised observations at
            the posterior mean); random acquisitions spread on their own.
    """

    scores: Callable[..., torch.Tensor]
    conditions_on_pending: bool


ACQUISITIONS: dict[str, Acquisition] = {
    "ucb": Acquisition(
        lambda post, *, sqrt_beta, epsilon, generator: upper_confidence_bound(post, sqrt_beta),
        conditions_on_pending=True,
    ),
    "uniform": Acquisition(
        lambda post, *, sqrt_beta, epsilon, generator: uniform(post, generator),
        conditions_on_pending=False,
    ),
    "ei": Acquisition(
        lambda post, *, sqrt_beta, epsilon, generator: expected_improvement(post),
        conditions_on_pending=True,
    ),
    "thompson": Acquisition(
        lambda post, *, sqrt_beta, epsilon, generator: thompson(post, generator),
        conditions_on_pending=False,
    ),
    "epsilon_greedy": Acquisition(
        lambda post, *, sqrt_beta, epsilon, generator: epsilon_greedy(post, epsilon, generator),
        conditions_on_pending=True,
    ),
}


def check_acquisition(name) -> str:
    """`name` if it is a registered acquisition, else a ValueError listing them."""
    if not isinstance(name, str) or name not in ACQUISITIONS:
        raise ValueError(f"Expected `acquisition` in {tuple(ACQUISITIONS)}, got {name!r}.")
    return name


def acquisition_scores(
    name: AcquisitionName,
    posterior: PolicyPosterior,
    *,
    sqrt_beta: float = 5.0,
    epsilon: float = 0.1,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """`(K,)` scores of the registered acquisition `name`.

    Examples:
        >>> p = PolicyPosterior(torch.tensor([1.0, 0.0]), torch.diag(torch.tensor([0.0, 1.0])))
        >>> acquisition_scores("ucb", p, sqrt_beta=2.0)
        tensor([1., 2.])
    """
    return ACQUISITIONS[check_acquisition(name)].scores(
        posterior, sqrt_beta=sqrt_beta, epsilon=epsilon, generator=generator
    )
