"""The prior covariance of :class:`~torchrl_aops.selection.models.gp.PolicyGP`: covariance terms.

The MAP objective (:mod:`~torchrl_aops.selection.models._gp_objective`) needs the prior
covariance matrix `(K, K)` (without the bias and the nugget), its parameters' log prior,
and the gradient of `sum(G * K(θ)) + log p(θ)` for a matrix `G`; a term gives them:

- :class:`DistanceCovariance`: the built-in kernels (`sigma_k^2 * shape(d / l)`),
  with analytic derivatives (the fast path);
- :class:`KernelCovariance`: any GPyTorch ``Kernel`` over policy indices, its
  gradient by torch autograd.
"""

from __future__ import annotations

import math
from typing import Protocol

import gpytorch
import numpy as np
import torch

from .kernels import shape, shape_and_derivative
from .priors import inverse_gamma_log_density


class CovarianceTerm(Protocol):
    """The prior covariance `(K, K)` (without the bias) as a function of its parameters."""

    num_params: int

    def matrix(self, params: np.ndarray, want_grad: bool) -> tuple[np.ndarray, float]:
        """The covariance matrix and the log prior of `params`."""

    def gradient(self, g_k: np.ndarray) -> list[float]:
        """`∂/∂params [sum(g_k * K) + log prior]` at the last :meth:`matrix` call."""


class DistanceCovariance:
    """`sigma_k^2 * sum_c w_c k_c(d / l)` of a distance matrix, with analytic derivatives.

    Args:
        distances: `(K, K)` policy distances.
        components: `(smoothness, weight)` pairs of the shape.
        p_out: `(alpha, beta)` of the inverse-gamma prior of `sigma_k^2`.
        p_len: `(alpha, beta)` of the inverse-gamma prior of the length-scale.
    """

    num_params = 2

    def __init__(self, distances: np.ndarray, components, p_out, p_len):
        self.distances = distances
        self.components = components
        self.p_out = p_out
        self.p_len = p_len

    def matrix(self, params: np.ndarray, want_grad: bool) -> tuple[np.ndarray, float]:
        s2k, ell = math.exp(params[0]), math.exp(params[1])
        if want_grad:
            e, de = shape_and_derivative(self.components, self.distances / ell)
        else:
            e, de = shape(self.components, self.distances / ell), None
        lo, g_out = inverse_gamma_log_density(np.array(s2k), *self.p_out, with_derivative=True)
        ll, g_len = inverse_gamma_log_density(np.array(ell), *self.p_len, with_derivative=True)
        self._last = (s2k, e, de, g_out, g_len)
        return s2k * e, lo + ll

    def gradient(self, g_k: np.ndarray) -> list[float]:
        s2k, e, de, g_out, g_len = self._last
        return [
            float((g_k * e).sum()) * s2k + float(g_out),
            float((g_k * de).sum()) * s2k + float(g_len),
        ]


class KernelCovariance:
    """Any GPyTorch kernel over policy indices `(K, 1)`; gradients by torch autograd.

    The parameters are the kernel's raw (unconstrained) parameters, in the
    order of `kernel.parameters()`; the log prior is the sum of the priors
    registered on the kernel and its sub-kernels.

    Args:
        kernel: a float64 :class:`gpytorch.kernels.Kernel` taking policy
            indices as float inputs of shape `(K, 1)`.
        num_policies: K.
        indices: the policies of the matrix (default: all K, in order).
    """

    def __init__(
        self,
        kernel: gpytorch.kernels.Kernel,
        num_policies: int,
        indices: np.ndarray | None = None,
    ):
        self.kernel = kernel
        self.params = [p for p in kernel.parameters() if p.requires_grad]
        self.num_params = sum(p.numel() for p in self.params)
        idx = np.arange(num_policies) if indices is None else np.asarray(indices)
        self.x = torch.as_tensor(idx, dtype=torch.float64).unsqueeze(-1)
        # The last matrix and log prior with their autograd graph (matrix(want_grad=True)).
        self._graph: tuple[torch.Tensor, torch.Tensor] | None = None

    def values(self) -> np.ndarray:
        """The current raw parameter values, flat."""
        if not self.params:
            return np.zeros(0)
        return torch.cat([p.detach().reshape(-1) for p in self.params]).double().numpy().copy()

    def write(self, params: np.ndarray) -> None:
        """Set the raw parameters from a flat vector."""
        i = 0
        with torch.no_grad():
            for p in self.params:
                n = p.numel()
                p.copy_(torch.as_tensor(np.asarray(params[i : i + n])).reshape(p.shape))
                i += n

    def torch_matrix(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The `(K, K)` covariance and the kernel's log prior, as (differentiable) tensors."""
        with gpytorch.settings.lazily_evaluate_kernels(False):
            k = self.kernel(self.x, self.x).to_dense()
        lp = torch.zeros((), dtype=torch.float64)
        for _, module, prior, closure, _ in self.kernel.named_priors():
            lp = lp + prior.log_prob(closure(module)).sum()
        return k, lp

    def matrix(self, params: np.ndarray, want_grad: bool) -> tuple[np.ndarray, float]:
        self.write(params)
        with torch.set_grad_enabled(want_grad):
            k, lp = self.torch_matrix()
        self._graph = (k, lp) if want_grad else None
        return k.detach().numpy().astype(np.float64, copy=True), float(lp.detach())

    def gradient(self, g_k: np.ndarray) -> list[float]:
        assert self._graph is not None, "gradient() reads the graph of matrix(want_grad=True)"
        k, lp = self._graph
        target = (k * torch.from_numpy(g_k).to(k)).sum() + lp
        grads = torch.autograd.grad(target, self.params, allow_unused=True)
        out = [
            torch.zeros(p.numel(), dtype=torch.float64) if g is None else g.reshape(-1).double()
            for p, g in zip(self.params, grads, strict=True)
        ]
        return torch.cat(out).tolist() if out else []
