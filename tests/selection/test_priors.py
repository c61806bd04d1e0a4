"""Tests for torchrl_aops.selection.models.priors: the inverse-gamma prior."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from scipy import integrate, stats

from torchrl_aops.selection.models.priors import InverseGammaPrior


@pytest.mark.parametrize(("alpha", "beta"), [(1.0, 1.0), (2.0, 3.0), (5.0, 0.5), (0.7, 12.0)])
def test_log_density_matches_scipy(alpha, beta):
    prior = InverseGammaPrior(alpha, beta)
    x = torch.logspace(-2, 2, 25, dtype=torch.float64)
    expected = stats.invgamma(alpha, scale=beta).logpdf(x.numpy())
    assert prior.log_prob(x).tolist() == pytest.approx(expected.tolist(), rel=1e-5)


@pytest.mark.parametrize(("alpha", "beta"), [(2.0, 3.0), (5.0, 0.5)])
def test_density_integrates_to_one(alpha, beta):
    prior = InverseGammaPrior(alpha, beta)

    def pdf(x):
        return float(prior.log_prob(torch.tensor(x, dtype=torch.float64)).exp())

    total, _ = integrate.quad(pdf, 0.0, np.inf)
    assert total == pytest.approx(1.0, abs=1e-6)


def test_mode_and_from_mode():
    assert float(InverseGammaPrior(2.0, 3.0).mode) == pytest.approx(1.0)
    prior = InverseGammaPrior.from_mode(0.3, concentration=5.0)
    assert float(prior.mode) == pytest.approx(0.3)
    assert float(prior.concentration) == 5.0 and float(prior.rate) == pytest.approx(1.8)
    # the density peaks at the mode
    x = torch.linspace(0.05, 2.0, 2000, dtype=torch.float64)
    assert float(x[prior.log_prob(x).argmax()]) == pytest.approx(0.3, abs=2e-3)


def test_vanishes_at_zero_faster_than_any_power():
    # what keeps a noise variance away from zero: log p(x) -> -inf like -beta / x
    prior = InverseGammaPrior(5.0, 1.0)
    assert float(prior.log_prob(torch.tensor(1e-3))) < -900
    assert float(prior.log_prob(torch.tensor(1e-4))) < -9000


@pytest.mark.parametrize("bad", [(0.0, 1.0), (1.0, -2.0), ([1.0, -1.0], 1.0)])
def test_rejects_non_positive_parameters(bad):
    with pytest.raises(ValueError, match="Expected positive `concentration` and `rate`"):
        InverseGammaPrior(*bad)


def test_expand_and_batched_parameters():
    prior = InverseGammaPrior(torch.tensor([2.0, 5.0]), torch.tensor([3.0, 0.5]))
    x = torch.tensor([1.0, 0.2], dtype=torch.float64)
    expected = [
        stats.invgamma(2.0, scale=3.0).logpdf(1.0),
        stats.invgamma(5.0, scale=0.5).logpdf(0.2),
    ]
    assert prior.log_prob(x).tolist() == pytest.approx(expected, rel=1e-5)
    wide = InverseGammaPrior(2.0, 3.0).expand((3,))
    assert isinstance(wide, InverseGammaPrior) and wide.concentration.shape == (3,)
    assert wide.log_prob(torch.ones(3)).tolist() == pytest.approx([-0.8028] * 3, abs=1e-4)


def test_is_a_gpytorch_prior_that_registers_on_a_module():
    prior = InverseGammaPrior(3.0, 2.0)
    assert isinstance(prior, gpytorch.priors.Prior)
    kernel = gpytorch.kernels.RBFKernel(lengthscale_prior=prior)
    kernel.lengthscale = 0.8
    (name, _, registered, closure, _), *rest = list(kernel.named_priors())
    assert rest == [] and name == "lengthscale_prior" and registered is prior
    value = closure(kernel).detach()
    assert float(registered.log_prob(value).sum()) == pytest.approx(
        stats.invgamma(3.0, scale=2.0).logpdf(0.8), rel=1e-5
    )
    # its parameters are buffers, saved with the module that holds it
    state = prior.state_dict()
    assert sorted(float(v) for v in state.values()) == [2.0, 3.0]
