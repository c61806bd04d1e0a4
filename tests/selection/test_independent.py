"""The independent model against the paper's closed form and the authors' coordinate ascent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_aops.selection.models.independent import IndependentModel
from torchrl_aops.selection.observations import PolicyObservations


def _coordinate_ascent(x, alpha, beta, prior_mean=0.0, prior_std=1000.0, steps=2000):
    """The authors' SingleBayesArm MAP (coordinate ascent) on observations x."""
    t, mx, mx2 = len(x), np.mean(x), np.mean(np.square(x))
    varx = mx2 - mx**2
    mu, sigma2 = prior_mean, beta / (alpha + 1)
    for _ in range(steps):
        sigma2 = (beta + 0.5 * t * ((mx - mu) ** 2 + varx)) / (alpha + 0.5 * t + 1)
        ratio = sigma2 / prior_std**2
        mu = (t * mx + ratio * prior_mean) / (t + ratio)
    return mu, np.sqrt(sigma2 / (t + sigma2 / prior_std**2))


def test_independent_equals_closed_form_and_reference_ascent():
    ope = torch.tensor([[10.0, 20.0, 5.0]], dtype=torch.float64)
    obs = PolicyObservations.empty(3, ope=ope)
    returns = {0: [12.0, 9.5, 14.0], 1: [18.0], 2: []}
    for k, rs in returns.items():
        for r in rs:
            obs.add_return(k, r)
    post = IndependentModel(alpha=1.0, beta=1000.0).posterior(obs)
    for k in range(3):
        x = [float(ope[0, k])] + returns[k]
        t, m = len(x), np.mean(x)
        sigma2 = (1000.0 + 0.5 * np.sum((np.array(x) - m) ** 2)) / (1.0 + t / 2 + 1)
        assert float(post.mean[k]) == pytest.approx(m, rel=1e-12)
        assert float(post.std[k]) == pytest.approx(np.sqrt(sigma2 / t), rel=1e-12)
        mu_ref, std_ref = _coordinate_ascent(x, 1.0, 1000.0, prior_std=1e7)  # flat-prior limit
        assert float(post.mean[k]) == pytest.approx(mu_ref, rel=1e-8)
        assert float(post.std[k]) == pytest.approx(std_ref, rel=1e-6)
    # Off-diagonal covariance is zero: policies share nothing.
    assert float(post.covariance[0, 1]) == 0.0


def test_independent_without_ope_or_data_is_the_prior():
    obs = PolicyObservations.empty(2)
    post = IndependentModel(prior_mean=1.0, prior_std=3.0).posterior(obs)
    torch.testing.assert_close(post.mean, torch.tensor([1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(post.std, torch.tensor([3.0, 3.0], dtype=torch.float64))


def test_independent_rejects_bad_prior():
    with pytest.raises(ValueError, match="alpha"):
        IndependentModel(alpha=0.0)
