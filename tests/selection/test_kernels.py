"""Kernels over policy indices and the inverse-gamma prior."""

from __future__ import annotations

import math

import pytest
import torch
from gpytorch.kernels import ConstantKernel, ScaleKernel

from torchrl_aops.selection.models.kernels import PolicyDistanceKernel, policy_kernel
from torchrl_aops.selection.models.priors import InverseGammaPrior


@pytest.mark.parametrize(
    "name,fn",
    [
        ("matern12", lambda r: math.exp(-r)),
        ("matern32", lambda r: (1 + math.sqrt(3) * r) * math.exp(-math.sqrt(3) * r)),
        (
            "matern52",
            lambda r: (1 + math.sqrt(5) * r + 5 * r * r / 3) * math.exp(-math.sqrt(5) * r),
        ),
        ("rbf", lambda r: math.exp(-0.5 * r * r)),
        (
            "matern12+52",
            lambda r: (
                0.2 * math.exp(-r)
                + 0.8 * (1 + math.sqrt(5) * r + 5 * r * r / 3) * math.exp(-math.sqrt(5) * r)
            ),
        ),
    ],
)
def test_kernel_values_by_hand(name, fn):
    d = torch.tensor([[0.0, 0.3, 1.2], [0.3, 0.0, 0.9], [1.2, 0.9, 0.0]])
    k = PolicyDistanceKernel(d, name)
    k.lengthscale = 0.7
    x = torch.arange(3.0).unsqueeze(-1)
    out = k(x).to_dense().detach()
    for i in range(3):
        for j in range(3):
            assert float(out[i, j]) == pytest.approx(fn(float(d[i, j]) / 0.7), rel=1e-5)
    diag = k(x, diag=True).detach()
    torch.testing.assert_close(diag, torch.ones(3))


def test_policy_kernel_is_scaled_plus_constant():
    d = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    kern = policy_kernel(d, "matern12")
    assert isinstance(kern.kernels[0], ScaleKernel) and isinstance(kern.kernels[1], ConstantKernel)
    kern.kernels[0].outputscale = 2.0
    kern.kernels[0].base_kernel.lengthscale = 1.0
    kern.kernels[1].constant = torch.tensor(0.5)
    x = torch.arange(2.0).unsqueeze(-1)
    out = kern(x).to_dense().detach()
    assert float(out[0, 1]) == pytest.approx(2.0 * math.exp(-1.0) + 0.5, rel=1e-5)


def test_inverse_gamma_prior_matches_torch_and_mode():
    p = InverseGammaPrior.from_mode(0.5, 3.0)
    assert float(p.mode) == pytest.approx(0.5)
    x = torch.tensor([0.1, 1.0, 5.0])
    torch.testing.assert_close(
        p.log_prob(x), torch.distributions.InverseGamma(3.0, 2.0).log_prob(x)
    )
    with pytest.raises(ValueError, match="concentration"):
        InverseGammaPrior(-1.0, 1.0)


def test_kernel_rejects_bad_distances():
    with pytest.raises(ValueError, match="square"):
        PolicyDistanceKernel(torch.zeros(2, 3))
