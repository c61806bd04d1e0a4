"""The independent policy model (`Ind` in the paper): one Bayesian arm per policy.

Each policy's observations `x_1..x_t` (its OPE estimate, counted as one
pseudo-return as in the authors' code, followed by its episodic returns) are
`N(mu_k, sigma_k^2)` with a flat prior on `mu_k` and `sigma_k^2 ~ IG(alpha, beta)`
(`alpha = 1`, `beta = 1000` in the paper). The joint MAP, which the authors
reach by coordinate ascent, has the closed form

    mu_k = mean(x),   sigma_k^2 = (beta + ½ Σ (x - mean(x))²) / (alpha + t/2 + 1),

and the posterior of `mu_k` given `sigma_k^2` is `N(mean(x), sigma_k^2 / t)`. A
policy with no observation keeps the prior `N(prior_mean, prior_std^2)`.
Policies share nothing, so a return teaches nothing about the others.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from ...errors import ArgumentError
from ..influence import ObservationInfluence, observation_influence
from ..observations import PolicyObservations
from ..posterior import PolicyPosterior

__all__ = ["IndependentModel"]


class IndependentModel:
    """Independent Bayesian arms with OPE as one pseudo-observation of each.

    Args:
        alpha: inverse-gamma shape of each arm's noise variance.
        beta: inverse-gamma scale of each arm's noise variance (raw units).
        prior_mean: mean of an arm with no observation at all.
        prior_std: standard deviation of an arm with no observation at all.

    Examples:
        >>> import torch
        >>> from torchrl_aops.selection.observations import PolicyObservations
        >>> obs = PolicyObservations.empty(2, ope=torch.tensor([[10.0, 20.0]], dtype=torch.float64))
        >>> obs.add_return(0, 12.0)
        >>> IndependentModel().posterior(obs).mean
        tensor([11., 20.], dtype=torch.float64)
    """

    def __init__(
        self,
        *,
        alpha: float = 1.0,
        beta: float = 1000.0,
        prior_mean: float = 0.0,
        prior_std: float = 1000.0,
    ):
        if not alpha > 0 or not beta > 0 or not prior_std > 0:
            raise ArgumentError(
                "Expected positive `alpha`, `beta` and `prior_std`, "
                f"got {alpha}, {beta} and {prior_std}."
            )
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.prior_mean = float(prior_mean)
        self.prior_std = float(prior_std)

    def fit(
        self, obs: PolicyObservations, *, max_iter: int = 100, warm_start: bool = True
    ) -> float:
        """Nothing to fit: the posterior is closed form."""
        return float("nan")

    def set_distances(self, distances) -> None:
        """Policies share nothing: distances are not used."""

    def arm_statistics(self, obs: PolicyObservations):
        """Per-policy `(t, mean, scatter)` of the OPE pseudo-return and the returns."""
        have = ~torch.isnan(obs.ope)
        t_ope = have.sum(0).to(torch.float64)
        ope0 = obs.ope.nan_to_num(0.0)
        ope_mean = torch.where(t_ope > 0, ope0.sum(0) / t_ope.clamp_min(1), torch.zeros_like(t_ope))
        ope_m2 = (have * (ope0 - ope_mean).square()).sum(0)
        n = obs.count
        t = t_ope + n
        mean = torch.where(
            t > 0, (t_ope * ope_mean + n * obs.mean) / t.clamp_min(1), torch.zeros_like(t)
        )
        # Chan et al.'s merge of two groups' scatter.
        scatter = ope_m2 + obs.m2 + t_ope * n / t.clamp_min(1) * (obs.mean - ope_mean).square()
        return t, mean, scatter

    def posterior(self, obs: PolicyObservations) -> PolicyPosterior:
        t, mean, scatter = self.arm_statistics(obs)
        sigma2 = (self.beta + 0.5 * scatter) / (self.alpha + 0.5 * t + 1.0)
        var = torch.where(t > 0, sigma2 / t.clamp_min(1), torch.full_like(t, self.prior_std**2))
        mean = torch.where(t > 0, mean, torch.full_like(t, self.prior_mean))
        return PolicyPosterior(mean=mean, covariance=torch.diag(var))

    def observation_influence(
        self, obs: PolicyObservations, posterior: PolicyPosterior | None = None
    ) -> ObservationInfluence:
        """The weight of each kind of observation in each posterior mean.

        An arm's mean is the plain average of its `t` observations: each OPE
        estimate and each return weighs `1 / t`, and other policies weigh nothing
        (`posterior` is not needed; it is accepted like the GP's).

        Examples:
            >>> import torch
            >>> from torchrl_aops.selection.observations import PolicyObservations
            >>> obs = PolicyObservations.empty(1, ope=torch.tensor([[10.0]], dtype=torch.float64))
            >>> for r in (11.0, 12.0, 13.0):
            ...     obs.add_return(0, r)
            >>> IndependentModel().observation_influence(obs).leaned_on(["fqe"])
            [{'returns': 0.75, 'other_returns': 0.0, 'fqe': 0.25}]
        """
        t, _, _ = self.arm_statistics(obs)
        seen = t > 0
        # Σ_kk = sigma2 / t and each observation's precision 1 / sigma2: weights 1 / t.
        var = torch.where(seen, 1.0 / t.clamp_min(1), torch.zeros_like(t))
        ope_prec = (~torch.isnan(obs.ope)).to(torch.float64)
        return observation_influence(torch.diag(var), ope_prec, obs.count.to(torch.float64))

    def hyperparameters(self) -> dict[str, float]:
        return {"alpha": self.alpha, "beta": self.beta}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Nothing fitted: an empty state."""
        return {}

    def load_state_dict(self, state_dict: Mapping[str, torch.Tensor]) -> None:
        """Accepts only the empty state of :meth:`state_dict`."""
        if state_dict:
            raise ArgumentError(
                f"Expected an empty IndependentModel state, got keys {sorted(state_dict)[:5]}."
            )
