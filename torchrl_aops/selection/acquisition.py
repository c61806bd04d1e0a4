"""Acquisition functions: a posterior in, one score per policy out.

They never fit anything; choosing the policy to roll out is :func:`select`,
an arg-max with random tie-breaking over the finite set of policies. Each is a
pure function (`upper_confidence_bound(posterior, sqrt_beta)`) and a class
bound to its own parameters, BoTorch's way: `ucb = UCB(sqrt_beta=5.0)`, then
`ucb(posterior)`. :data:`ACQUISITIONS` is the one registry of the names a
selector accepts, each mapped to its class.
"""

from __future__ import annotations

import abc
import inspect
import math
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from ..errors import ArgumentError, ArgumentTypeError
from . import _checks
from ._names import DEFAULT_EPSILON, DEFAULT_SQRT_BETA
from ._names import AcquisitionName as AcquisitionName  # equal to tuple(ACQUISITIONS), tested
from .posterior import PolicyPosterior

__all__ = [
    "ACQUISITIONS",
    "Acquisition",
    "AcquisitionName",
    "EI",
    "EpsilonGreedy",
    "Thompson",
    "UCB",
    "Uniform",
    "acquisition_scores",
    "build_acquisition",
    "check_acquisition",
    "epsilon_greedy",
    "expected_improvement",
    "select",
    "thompson",
    "uniform",
    "upper_confidence_bound",
]


def upper_confidence_bound(
    posterior: PolicyPosterior, sqrt_beta: float = DEFAULT_SQRT_BETA
) -> torch.Tensor:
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
    safe = std.clamp_min(1e-300)  # 0 in float32: then any positive value (masked below)
    safe = torch.where(safe > 0, safe, torch.ones_like(safe))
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
    posterior: PolicyPosterior,
    epsilon: float = DEFAULT_EPSILON,
    generator: torch.Generator | None = None,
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


class Acquisition(abc.ABC):
    """An acquisition bound to its own parameters: `acquisition(posterior) -> (K,)` scores.

    Made with its parameters, then called on posteriors, BoTorch's way
    (`UCB(sqrt_beta=5.0)(posterior)`); it never fits anything.

    Attributes:
        conditions_on_pending: whether a batch (or pending rollouts) is
            conditioned on by "kriging believer" (fantasised observations at
            the posterior mean); random acquisitions spread on their own.
    """

    conditions_on_pending: ClassVar[bool] = True

    @abc.abstractmethod
    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        """`(K,)` scores of the policies under `posterior`."""

    @classmethod
    def scores(
        cls,
        posterior: PolicyPosterior,
        *,
        sqrt_beta: float = DEFAULT_SQRT_BETA,
        epsilon: float = DEFAULT_EPSILON,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Deprecated: the 0.1 registry entries' call; bind the parameters, then call."""
        warnings.warn(
            "`ACQUISITIONS[name].scores(posterior, ...)` is deprecated (0.2): build the "
            "acquisition with its own parameters, e.g. `UCB(sqrt_beta=5.0)(posterior)`, or use "
            "`build_acquisition(name, ...)`; `scores` goes in 0.3.",
            DeprecationWarning,
            stacklevel=2,
        )
        return _bind(cls, sqrt_beta=sqrt_beta, epsilon=epsilon, generator=generator)(posterior)


def _check_generator(generator) -> None:
    if generator is not None and not isinstance(generator, torch.Generator):
        raise ArgumentTypeError(
            f"Expected `generator` to be a torch.Generator or None, got {type(generator).__name__}."
        )


@dataclass(frozen=True)
class UCB(Acquisition):
    """Upper confidence bound, :func:`upper_confidence_bound` with its `sqrt_beta`.

    Examples:
        >>> p = PolicyPosterior(torch.tensor([1.0, 0.0]), torch.diag(torch.tensor([0.0, 1.0])))
        >>> UCB(sqrt_beta=2.0)(p)
        tensor([1., 2.])
    """

    sqrt_beta: float = DEFAULT_SQRT_BETA
    conditions_on_pending: ClassVar[bool] = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "sqrt_beta", _checks.real(self.sqrt_beta, "sqrt_beta", lo=0.0))

    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        return upper_confidence_bound(posterior, self.sqrt_beta)


@dataclass(frozen=True)
class EI(Acquisition):
    """Expected improvement, :func:`expected_improvement` over `best` (None: the highest mean).

    Examples:
        >>> p = PolicyPosterior(torch.tensor([0.0, 0.0]), torch.diag(torch.tensor([1.0, 0.0])))
        >>> EI()(p).round(decimals=4)
        tensor([0.3989, 0.0000])
    """

    best: float | None = None
    conditions_on_pending: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if self.best is not None:
            object.__setattr__(self, "best", _checks.real(self.best, "best"))

    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        return expected_improvement(posterior, self.best)


@dataclass(frozen=True)
class Thompson(Acquisition):
    """Thompson sampling, :func:`thompson` with draws from `generator`.

    Examples:
        >>> p = PolicyPosterior(torch.tensor([0.0, 5.0]), torch.diag(torch.tensor([1e-6, 1e-6])))
        >>> select(Thompson(generator=torch.Generator().manual_seed(0))(p))
        1
    """

    generator: torch.Generator | None = None
    conditions_on_pending: ClassVar[bool] = False

    def __post_init__(self) -> None:
        _check_generator(self.generator)

    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        return thompson(posterior, self.generator)


@dataclass(frozen=True)
class Uniform(Acquisition):
    """A uniformly random policy, :func:`uniform` with draws from `generator`."""

    generator: torch.Generator | None = None
    conditions_on_pending: ClassVar[bool] = False

    def __post_init__(self) -> None:
        _check_generator(self.generator)

    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        return uniform(posterior, self.generator)


@dataclass(frozen=True)
class EpsilonGreedy(Acquisition):
    """:func:`epsilon_greedy` with its `epsilon` and draws from `generator`.

    Examples:
        >>> p = PolicyPosterior(torch.tensor([0.0, 1.0]), torch.eye(2))
        >>> select(EpsilonGreedy(epsilon=0.0)(p))
        1
    """

    epsilon: float = DEFAULT_EPSILON
    generator: torch.Generator | None = None
    conditions_on_pending: ClassVar[bool] = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "epsilon", _checks.real(self.epsilon, "epsilon", lo=0.0, hi=1.0))
        _check_generator(self.generator)

    def __call__(self, posterior: PolicyPosterior) -> torch.Tensor:
        return epsilon_greedy(posterior, self.epsilon, self.generator)


# The one registry of the names a selector accepts: name -> the acquisition's constructor,
# which takes that acquisition's own parameters only.
ACQUISITIONS: dict[str, type[Acquisition]] = {
    "ucb": UCB,
    "uniform": Uniform,
    "ei": EI,
    "thompson": Thompson,
    "epsilon_greedy": EpsilonGreedy,
}


def check_acquisition(name) -> str:
    """`name` if it is a registered acquisition, else a ValueError listing them."""
    if not isinstance(name, str) or name not in ACQUISITIONS:
        raise ArgumentError(f"Expected `acquisition` in {tuple(ACQUISITIONS)}, got {name!r}.")
    return name


def _bind(kind: type[Acquisition], **options: Any) -> Acquisition:
    taken = inspect.signature(kind).parameters
    return kind(**{k: v for k, v in options.items() if k in taken})


def build_acquisition(name: AcquisitionName, **options: Any) -> Acquisition:
    """The registered acquisition `name`, bound to those of `options` it takes.

    A caller that holds several acquisitions' parameters (a selector's
    `sqrt_beta`, `epsilon` and random generator) offers them all; each
    acquisition takes its own (UCB `sqrt_beta`, Thompson `generator`, ...).

    Examples:
        >>> build_acquisition("ucb", sqrt_beta=2.0, epsilon=0.3)
        UCB(sqrt_beta=2.0)
        >>> build_acquisition("epsilon_greedy", sqrt_beta=2.0, epsilon=0.3)
        EpsilonGreedy(epsilon=0.3, generator=None)
    """
    return _bind(ACQUISITIONS[check_acquisition(name)], **options)


def acquisition_scores(
    name: AcquisitionName,
    posterior: PolicyPosterior,
    *,
    sqrt_beta: float = DEFAULT_SQRT_BETA,
    epsilon: float = DEFAULT_EPSILON,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """`(K,)` scores of the registered acquisition `name` (built, then called once).

    Examples:
        >>> p = PolicyPosterior(torch.tensor([1.0, 0.0]), torch.diag(torch.tensor([0.0, 1.0])))
        >>> acquisition_scores("ucb", p, sqrt_beta=2.0)
        tensor([1., 2.])
    """
    return build_acquisition(name, sqrt_beta=sqrt_beta, epsilon=epsilon, generator=generator)(
        posterior
    )
