"""Tests for torchrl_aops.selection.posterior against closed forms of a Gaussian."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_aops.selection.posterior import PolicyPosterior


def normal_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def normal_pdf(x: float) -> float:
    return math.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)


def two_policies(m0=0.0, m1=0.7, v0=1.0, v1=2.0, c=0.4) -> PolicyPosterior:
    mean = torch.tensor([m0, m1], dtype=torch.float64)
    cov = torch.tensor([[v0, c], [c, v1]], dtype=torch.float64)
    return PolicyPosterior(mean, cov)


def test_needs_a_covariance():
    mean = torch.zeros(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="needs `covariance`, or `variance` and `covariance_fn`"):
        PolicyPosterior(mean)
    with pytest.raises(ValueError, match="needs `covariance`"):
        PolicyPosterior(mean, variance=torch.ones(2))  # no way to get the covariance


def test_lazy_covariance_is_computed_once_and_only_when_needed():
    calls = []
    cov = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)

    def covariance_fn():
        calls.append(1)
        return cov

    post = PolicyPosterior(
        torch.zeros(2, dtype=torch.float64),
        variance=cov.diagonal().clone(),
        covariance_fn=covariance_fn,
    )
    assert post.std.tolist() == pytest.approx([math.sqrt(2.0), 1.0])  # UCB needs no more
    assert calls == []
    assert torch.equal(post.covariance, cov) and torch.equal(post.covariance, cov)
    assert calls == [1]


def test_variance_is_clamped_at_zero():
    # round-off can give a tiny negative diagonal; a standard deviation must stay real
    cov = torch.tensor([[-1e-15, 0.0], [0.0, 4.0]], dtype=torch.float64)
    post = PolicyPosterior(torch.zeros(2, dtype=torch.float64), cov)
    assert post.variance.tolist() == [0.0, 4.0] and post.std.tolist() == [0.0, 2.0]
    assert post.num_policies == 2


def test_samples_have_the_posterior_moments_and_are_seeded():
    post = two_policies()
    g = torch.Generator().manual_seed(0)
    s = post.sample(200_000, generator=g)
    assert s.shape == (200_000, 2) and s.dtype == torch.float64
    assert s.mean(0).tolist() == pytest.approx([0.0, 0.7], abs=0.01)
    assert torch.cov(s.T).flatten().tolist() == pytest.approx([1.0, 0.4, 0.4, 2.0], abs=0.02)
    again = post.sample(5, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again, post.sample(5, generator=torch.Generator().manual_seed(3)))


def test_probability_best_matches_the_closed_form():
    post = two_policies()
    # P(mu_1 > mu_0) = Phi((m1 - m0) / sd(mu_1 - mu_0))
    sd = math.sqrt(1.0 + 2.0 - 2 * 0.4)
    expected = normal_cdf(0.7 / sd)
    p = post.probability_best(200_000, generator=torch.Generator().manual_seed(1))
    assert float(p.sum()) == pytest.approx(1.0)
    assert float(p[1]) == pytest.approx(expected, abs=0.005)


def test_expected_regret_matches_the_closed_form():
    post = two_policies()
    # E[max(mu) - mu_0] = E[(mu_1 - mu_0)^+] = d Phi(d / s) + s phi(d / s)
    d, s = 0.7, math.sqrt(1.0 + 2.0 - 2 * 0.4)
    expected_0 = d * normal_cdf(d / s) + s * normal_pdf(d / s)
    # and choosing policy 1: E[(mu_0 - mu_1)^+]
    expected_1 = -d * normal_cdf(-d / s) + s * normal_pdf(d / s)
    g = torch.Generator().manual_seed(2)
    assert post.expected_regret(0, 200_000, generator=g) == pytest.approx(expected_0, abs=0.01)
    assert post.expected_regret(1, 200_000, generator=g) == pytest.approx(expected_1, abs=0.01)


def test_a_certain_posterior_has_no_regret():
    mean = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64)
    post = PolicyPosterior(mean, torch.zeros(3, 3, dtype=torch.float64))
    assert post.probability_best(100).tolist() == [0.0, 1.0, 0.0]
    assert post.expected_regret(1, 100) == pytest.approx(0.0)
    assert post.expected_regret(0, 100) == pytest.approx(2.0)


def test_rank_deficient_and_indefinite_covariances_still_sample():
    mean = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    # perfectly correlated: singular but positive semi-definite (jittered Cholesky)
    singular = torch.ones(3, 3, dtype=torch.float64)
    s = PolicyPosterior(mean, singular).sample(20_000, torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    diffs = s - s[:, :1]  # every sample moves all three together
    assert diffs.std(0).max() < 1e-3
    # slightly indefinite (an eigenvalue of -0.05): falls back to the eigen-decomposition,
    # dropping the negative direction
    indefinite = torch.tensor(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 1.05], [0.0, 1.05, 1.0]], dtype=torch.float64
    )
    s = PolicyPosterior(mean, indefinite).sample(50_000, torch.Generator().manual_seed(0))
    assert torch.isfinite(s).all()
    evals, evecs = torch.linalg.eigh(indefinite)
    clipped = evecs @ torch.diag(evals.clamp_min(0)) @ evecs.T
    assert torch.cov(s.T).flatten().tolist() == pytest.approx(clipped.flatten().tolist(), abs=0.03)
