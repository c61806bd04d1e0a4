"""A Gaussian posterior over the values of K policies."""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["PolicyPosterior"]


class PolicyPosterior:
    """Joint Gaussian belief over the policy values `mu`.

    Args:
        mean: `(K,)` posterior mean.
        covariance: `(K, K)` posterior covariance, or None with `covariance_fn`.
        variance: `(K,)` its diagonal, if known without the full matrix.
        covariance_fn: computes the covariance on first use (the GP's full
            covariance costs an extra `O(K^3)` product that UCB never needs).
    """

    def __init__(
        self,
        mean: torch.Tensor,
        covariance: torch.Tensor | None = None,
        *,
        variance: torch.Tensor | None = None,
        covariance_fn: Callable[[], torch.Tensor] | None = None,
    ):
        if covariance is None and (covariance_fn is None or variance is None):
            raise ValueError(
                "PolicyPosterior needs `covariance`, or `variance` and `covariance_fn`."
            )
        self.mean = mean
        self._covariance = covariance
        self._variance = variance
        self._covariance_fn = covariance_fn

    @property
    def covariance(self) -> torch.Tensor:
        if self._covariance is None:
            assert self._covariance_fn is not None  # __init__ requires one of the two
            self._covariance = self._covariance_fn()
        return self._covariance

    @property
    def num_policies(self) -> int:
        return self.mean.shape[0]

    @property
    def variance(self) -> torch.Tensor:
        if self._variance is not None:
            return self._variance.clamp_min(0.0)
        return self.covariance.diagonal().clamp_min(0.0)

    @property
    def std(self) -> torch.Tensor:
        return self.variance.sqrt()

    def _scale_tril(self) -> torch.Tensor:
        cov = 0.5 * (self.covariance + self.covariance.T)
        scale = float(cov.diagonal().abs().max().clamp_min(1e-300))
        eye = torch.eye(cov.shape[0], dtype=cov.dtype)
        for jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4):
            chol, info = torch.linalg.cholesky_ex(cov + jitter * scale * eye)
            if int(info) == 0:
                return chol
        # Indefinite beyond jitter: fall back to the eigen-decomposition.
        evals, evecs = torch.linalg.eigh(cov)
        return evecs * evals.clamp_min(0.0).sqrt()

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw `(num_samples, K)` joint samples of the policy values."""
        eps = torch.randn(
            num_samples, self.num_policies, dtype=self.mean.dtype, generator=generator
        )
        return self.mean + eps @ self._scale_tril().T

    def probability_best(
        self, num_samples: int = 4096, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """`(K,)` posterior probability that each policy has the highest value."""
        s = self.sample(num_samples, generator)
        counts = torch.bincount(s.argmax(-1), minlength=self.num_policies)
        return counts.to(self.mean.dtype) / num_samples

    def expected_regret(
        self, k: int, num_samples: int = 4096, generator: torch.Generator | None = None
    ) -> float:
        """Posterior expected simple regret `E[max_j mu_j - mu_k]` of choosing `k`."""
        s = self.sample(num_samples, generator)
        return float((s.max(-1).values - s[:, k]).mean())
