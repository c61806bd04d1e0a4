"""Which observations each posterior mean leaned on: the weight of every observation in it.

Both models are Gaussian in the policy values `mu` with independent Gaussian
observations (each OPE estimate of a policy, each policy's returns), so each
posterior mean is linear in the observations,

    mean_k = m + sum_i w_ki (y_i - m).

For a prior covariance `K` and observations `y_i` of `mu_j(i)` with precisions
`lambda_i`, the posterior mean is `m + Σ Aᵀ D⁻¹ (y - m)` with `Σ = (K⁻¹ + Aᵀ D⁻¹ A)⁻¹`
the posterior covariance (`A` picks the observed policy of each row, `D` the
noise variances): the weight of `y_i` in policy `k`'s mean is `Σ_k,j(i) lambda_i`.
This needs only the posterior covariance and the precisions a model already
has, for the GP and for the independent model alike (whose `Σ` is diagonal).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..errors import ArgumentError

__all__ = ["ObservationInfluence", "observation_influence"]


@dataclass(frozen=True)
class ObservationInfluence:
    """How much weight each kind of observation has in each policy's posterior mean.

    Each entry is a sum of absolute weights `|w_ki|` (see the module's docstring):
    `1` is one observation taken as it is, as an independent arm takes its only
    return.

    Attributes:
        own_returns: `(K,)` weight of policy `k`'s own returns in its mean.
        other_returns: `(K,)` weight of the other policies' returns in `k`'s mean.
        ope: `(M, K)` weight of OPE source `m`'s estimates (of every policy) in `k`'s mean.
    """

    own_returns: torch.Tensor
    other_returns: torch.Tensor
    ope: torch.Tensor

    @property
    def num_policies(self) -> int:
        return int(self.own_returns.shape[0])

    def shares(self) -> torch.Tensor:
        """`(K, 2 + M)` the weights normalised to sum 1 per policy: own returns, others', OPE.

        A policy whose mean no observation moves (no OPE, no return near it)
        has a row of nan.

        Examples:
            >>> inf = ObservationInfluence(torch.tensor([3.0, 0.0]), torch.tensor([0.0, 0.0]),
            ...                            torch.tensor([[1.0, 0.0]]))
            >>> inf.shares()
            tensor([[0.7500, 0.0000, 0.2500],
                    [   nan,    nan,    nan]])
        """
        mass = torch.cat([self.own_returns[None], self.other_returns[None], self.ope]).T
        total = mass.sum(-1, keepdim=True)
        return torch.where(total > 0, mass / total.clamp_min(1e-300), float("nan"))

    def leaned_on(self, sources: Sequence[str] | None = None) -> list[dict[str, float] | None]:
        """Per policy, its :meth:`shares` by name (`None` where nothing moves its mean).

        Args:
            sources: a name for each OPE source (default `"ope"` for one, else
                `"ope_0"`, `"ope_1"`, ...).

        Returns:
            `K` dicts `{"returns": own, "other_returns": others', <source>: ...}`.

        Examples:
            >>> inf = ObservationInfluence(torch.tensor([1.0]), torch.tensor([0.0]),
            ...                            torch.tensor([[1.0]]))
            >>> inf.leaned_on(["fqe"])
            [{'returns': 0.5, 'other_returns': 0.0, 'fqe': 0.5}]
        """
        m = int(self.ope.shape[0])
        if sources is None:
            sources = ["ope"] if m == 1 else [f"ope_{i}" for i in range(m)]
        sources = list(sources)
        if len(sources) != m or len(set(sources)) != m:
            raise ArgumentError(f"Expected {m} distinct `sources` names, got {sources!r}.")
        keys = ["returns", "other_returns", *sources]
        out: list[dict[str, float] | None] = []
        for row in self.shares().tolist():
            if row[0] != row[0]:  # nan: no observation weighs
                out.append(None)
            else:
                out.append(dict(zip(keys, row, strict=True)))
        return out


def observation_influence(
    covariance: torch.Tensor, ope_precision: torch.Tensor, return_precision: torch.Tensor
) -> ObservationInfluence:
    """The :class:`ObservationInfluence` of a Gaussian model from its posterior and precisions.

    Args:
        covariance: `(K, K)` posterior covariance of the policy values.
        ope_precision: `(M, K)` precision (1 / noise variance, in the units of
            `covariance`) of each OPE estimate; 0 where a policy has none.
        return_precision: `(K,)` total precision of each policy's returns
            (`n_k / v_k` for `n_k` returns of variance `v_k`); 0 without returns.

    Examples:
        One policy, prior variance 1, one OPE estimate and one return, each of
        variance 1: the posterior variance is 1/3, each observation weighs 1/3.

        >>> inf = observation_influence(torch.tensor([[1 / 3]]), torch.tensor([[1.0]]),
        ...                             torch.tensor([1.0]))
        >>> round(float(inf.own_returns[0]), 4), round(float(inf.ope[0, 0]), 4)
        (0.3333, 0.3333)
    """
    cov = torch.as_tensor(covariance, dtype=torch.float64)
    k = cov.shape[-1]
    if cov.shape != (k, k):
        raise ArgumentError(f"Expected `covariance` of shape (K, K), got {tuple(cov.shape)}.")
    ope = torch.as_tensor(ope_precision, dtype=torch.float64).reshape(-1, k)
    ret = torch.as_tensor(return_precision, dtype=torch.float64)
    if ret.shape != (k,):
        raise ArgumentError(f"Expected `return_precision` of shape ({k},), got {tuple(ret.shape)}.")
    for name, t in (("ope_precision", ope), ("return_precision", ret)):
        if bool((t < 0).any()) or not bool(torch.isfinite(t).all()):
            raise ArgumentError(f"Expected `{name}` to be finite and non-negative.")
    a = cov.abs()
    own = a.diagonal() * ret
    return ObservationInfluence(
        own_returns=own,
        other_returns=(a @ ret - own).clamp_min(0.0),
        ope=(a @ ope.T).T,
    )
