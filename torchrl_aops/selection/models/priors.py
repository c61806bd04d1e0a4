"""Priors for MAP fitting of the hyper-parameters (GPyTorch has no inverse gamma)."""

from __future__ import annotations

import math

import numpy as np
import torch
from gpytorch.priors import Prior
from gpytorch.priors.utils import _bufferize_attributes
from scipy.special import gammaln
from torch.distributions import InverseGamma
from torch.nn import Module as TModule

from ...errors import ArgumentError

__all__ = ["InverseGammaPrior", "inverse_gamma_log_density"]


def inverse_gamma_log_density(x, concentration, rate, *, with_derivative: bool = False):
    """Log density of `IG(concentration, rate)` at `x`: the one formula of the package.

    `alpha log(beta) - log Γ(alpha) - (alpha + 1) log(x) - beta / x`, for torch
    tensors (:class:`InverseGammaPrior`, differentiable) and NumPy arrays or
    floats (the GP's analytic objective) alike.

    Args:
        x: positive values, tensor, array or float.
        concentration: the shape `alpha > 0` (broadcasts against `x`).
        rate: the scale `beta > 0` (broadcasts against `x`).
        with_derivative: also return the derivative with respect to `log x`,
            `-(alpha + 1) + beta / x`.

    Examples:
        >>> round(float(inverse_gamma_log_density(1.0, 2.0, 3.0)), 4)
        -0.8028
        >>> inverse_gamma_log_density(torch.tensor([1.0]), torch.tensor(2.0), torch.tensor(3.0))
        tensor([-0.8028])
    """
    if isinstance(x, torch.Tensor):
        a = torch.as_tensor(concentration).to(x)
        b = torch.as_tensor(rate).to(x)
        lp = a * b.log() - torch.lgamma(a) - (a + 1.0) * x.log() - b / x
    else:
        a, b = concentration, rate
        log_b = math.log(b) if isinstance(b, float) else np.log(b)
        lp = a * log_b - gammaln(a) - (a + 1.0) * np.log(x) - b / x
    if not with_derivative:
        return lp
    return lp, -(a + 1.0) + b / x


class InverseGammaPrior(Prior, InverseGamma):
    """Inverse gamma prior over a positive hyper-parameter (a variance or a length-scale).

    `pdf(x) = beta^alpha / Gamma(alpha) * x^(-alpha - 1) * exp(-beta / x)`. Its
    density vanishes at zero faster than any power, which is what keeps a noise
    variance from collapsing to zero when each policy has a single OPE value.
    Its mode is `beta / (alpha + 1)`.

    Args:
        concentration: the shape `alpha > 0`.
        rate: the scale `beta > 0`.

    Examples:
        >>> p = InverseGammaPrior(2.0, 3.0)
        >>> float(p.mode)
        1.0
        >>> round(float(p.log_prob(torch.tensor(1.0))), 4)
        -0.8028
    """

    def __init__(self, concentration, rate, validate_args=False, transform=None):
        TModule.__init__(self)
        concentration = torch.as_tensor(concentration, dtype=torch.get_default_dtype())
        rate = torch.as_tensor(rate, dtype=torch.get_default_dtype())
        if not bool((concentration > 0).all()) or not bool((rate > 0).all()):
            raise ArgumentError(
                "Expected positive `concentration` and `rate` for InverseGammaPrior, "
                f"got {concentration.tolist()} and {rate.tolist()}."
            )
        InverseGamma.__init__(self, concentration, rate, validate_args=validate_args)
        _bufferize_attributes(self, ("concentration", "rate"))
        self._transform = transform

    @classmethod
    def from_mode(cls, mode: float, concentration: float) -> InverseGammaPrior:
        """The prior with the given shape whose mode is `mode`."""
        return cls(concentration, mode * (concentration + 1.0))

    def log_prob(self, x):
        x = self.transform(x)
        return inverse_gamma_log_density(x, self.concentration, self.rate)

    def expand(self, batch_shape):
        batch_shape = torch.Size(batch_shape)
        return InverseGammaPrior(
            self.concentration.expand(batch_shape), self.rate.expand(batch_shape)
        )
