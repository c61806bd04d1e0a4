"""How far to trust each policy's OPE estimate: per-candidate multipliers of the OPE noise.

The paper's GP gives every OPE estimate of one source the same noise variance
`rho_m`. Where the candidates were trained offline, the estimate is good for
the policies that stay on the data and badly wrong for the ones that leave it
(FQE extrapolates their Q-values), so one shared variance is either too small
for the drifted ones or too large for the rest. This module scales the OPE
noise of each policy `k` by a multiplier `w_k` with parameters fitted with the
GP's other hyper-parameters (MAP):

    ope_var_mk = known_mk + rho_m * w_k,    w_k = (1 + tau * f_k) * u_k

- ``"support"``: `f_k >= 0` is a per-candidate feature saying how far the
  policy is from the data's support (e.g. the mean distance between its
  actions and the dataset's own actions on the fingerprint states,
  :func:`torchrl_aops.offline.support.support_distances`), divided by its
  mean over the candidates; the growth `tau >= 0` is fitted (log-normal
  prior), so the model learns from the returns it sees how much more the
  estimates of off-support policies err.
- ``"outlier"``: each `u_k` has its own inverse-gamma prior `IG(a, a + 1)`
  (mode 1), a MAP version of a Student-t OPE noise: an estimate far from what
  its own returns and similar policies' evidence say gets a large `u_k`
  instead of dragging the posterior.
- ``"support+outlier"``: both.
- ``"shared"``: `w_k = 1` (the paper).

The parameters are stored as a flat vector `theta` of log values
(`[log tau]` then `[log u_1 .. log u_K]`) at the end of the GP's optimisation
vector; :class:`OPETrust` maps it to `w` and back-propagates the gradient with
respect to `w`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...errors import ArgumentError
from .._names import TRUST_NAMES as TRUST_NAMES
from .._names import TrustName as TrustName
from ._trust_priors import TrustPriors as TrustPriors

__all__ = ["OPETrust", "TRUST_NAMES", "TrustName", "TrustPriors"]


class OPETrust:
    """Per-candidate OPE-noise multipliers `w = (1 + tau f) * u` and their priors.

    Args:
        kind: ``"support"``, ``"outlier"`` or ``"support+outlier"``
            (``"shared"`` needs no :class:`OPETrust`).
        support: `(K,)` non-negative support feature of each policy (needed
            by the kinds with ``"support"``).
        priors: see :class:`TrustPriors`.

    Examples:
        >>> import numpy as np
        >>> t = OPETrust("support", support=np.array([0.0, 1.0, 3.0]))
        >>> w = t.multipliers(np.array([np.log(2.0)]))
        >>> w  # the feature divided by its mean (4/3), growth 2
        array([1. , 2.5, 5.5])
    """

    def __init__(
        self,
        kind: TrustName,
        *,
        support: np.ndarray | torch.Tensor | None = None,
        priors: TrustPriors | None = None,
    ):
        if kind not in ("support", "outlier", "support+outlier"):
            raise ArgumentError(
                f"Expected `kind` in ('support', 'outlier', 'support+outlier'), got {kind!r}."
            )
        self.kind = kind
        self.priors = priors if priors is not None else TrustPriors()
        self.use_support = "support" in kind
        self.use_outlier = "outlier" in kind
        self.feature: np.ndarray | None = None
        if self.use_support:
            if support is None:
                raise ArgumentError(
                    f"Expected `support` (a (K,) feature per policy) with trust {kind!r}, got None."
                )
            self.set_support(support)
        if not self.priors.outlier_shape > 0:
            raise ArgumentError(f"Expected `outlier_shape` > 0, got {self.priors.outlier_shape!r}.")

    def set_support(self, support) -> None:
        """Replace the `(K,)` support feature (e.g. after a policy was added)."""
        f = np.asarray(
            support.detach().cpu().numpy() if isinstance(support, torch.Tensor) else support,
            dtype=np.float64,
        ).reshape(-1)
        if not np.isfinite(f).all() or (f < 0).any():
            raise ArgumentError(
                f"Expected `support` to be finite and >= 0, got {f.tolist()[:8]}"
                f"{'...' if f.size > 8 else ''}."
            )
        mean = f.mean() if f.size else 0.0
        self.feature = f / mean if mean > 0 else np.zeros_like(f)

    def num_params(self, k: int) -> int:
        """Length of the parameter block for `k` policies."""
        return int(self.use_support) + (k if self.use_outlier else 0)

    def initial(self, k: int) -> np.ndarray:
        """Starting parameters: `tau` at its prior median, every `u_k = 1`."""
        head = [math.log(self.priors.support_growth[0])] if self.use_support else []
        return np.asarray(head + ([0.0] * k if self.use_outlier else []), dtype=np.float64)

    def resize(self, theta: np.ndarray, k: int) -> np.ndarray:
        """`theta` for `k` policies: new policies start at `u = 1`, removed ones are dropped."""
        theta = np.asarray(theta, dtype=np.float64)
        if theta.size == self.num_params(k):
            return theta
        head = theta[:1] if self.use_support and theta.size else self.initial(0)
        if not self.use_outlier:
            return head
        u = theta[int(self.use_support) :]
        out = np.zeros(k)
        out[: min(k, u.size)] = u[:k]
        return np.concatenate([head, out])

    def _check(self, k: int) -> None:
        if self.use_support and (self.feature is None or self.feature.size != k):
            got = None if self.feature is None else self.feature.size
            raise ArgumentError(
                f"Expected a support feature for each of the {k} policies, got {got}; "
                "pass one support value per policy (and one with every added policy)."
            )

    def _parts(self, theta: np.ndarray, k: int):
        self._check(k)
        i = 0
        if self.use_support:
            assert self.feature is not None  # checked by _check
            tau = math.exp(float(theta[0]))
            g = 1.0 + tau * self.feature
            i = 1
        else:
            tau, g = 0.0, np.ones(k)
        u = np.exp(theta[i : i + k]) if self.use_outlier else np.ones(k)
        return tau, g, u

    def multipliers(self, theta: np.ndarray, k: int | None = None) -> np.ndarray:
        """`(K,)` multipliers `w` of the OPE noise."""
        k = self._infer_k(theta) if k is None else k
        _, g, u = self._parts(theta, k)
        return g * u

    def multipliers_torch(self, theta: torch.Tensor, k: int) -> torch.Tensor:
        """:meth:`multipliers` in torch (differentiable), for the reference likelihood."""
        self._check(k)
        i = 0
        w = torch.ones(k, dtype=torch.float64)
        if self.use_support:
            w = 1.0 + theta[0].exp() * torch.as_tensor(self.feature)
            i = 1
        if self.use_outlier:
            w = w * theta[i : i + k].exp()
        return w

    def _infer_k(self, theta: np.ndarray) -> int:
        if self.use_outlier:
            return int(np.asarray(theta).size) - int(self.use_support)
        feature = self.feature
        if feature is None:
            raise ArgumentError(
                "Expected support values for the support-dependent OPE noise; none set."
            )
        self._check(feature.size)
        return int(feature.size)

    def gradient(self, theta: np.ndarray, k: int, grad_w: np.ndarray) -> np.ndarray:
        """Gradient w.r.t. `theta` of a function whose gradient w.r.t. `w` is `grad_w` `(K,)`."""
        tau, g, u = self._parts(theta, k)
        out = []
        if self.use_support:
            out.append(float((grad_w * u * tau * self.feature).sum()))
        if self.use_outlier:
            out.extend((grad_w * g * u).tolist())
        return np.asarray(out, dtype=np.float64)

    def log_prior(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """Log prior of the parameters (natural units) and its gradient in `theta`."""
        theta = np.asarray(theta, dtype=np.float64)
        lp, grad = 0.0, np.zeros_like(theta)
        i = 0
        if self.use_support:
            med, sd = self.priors.support_growth
            z = (theta[0] - math.log(med)) / sd
            lp += -0.5 * z * z - math.log(sd * math.sqrt(2.0 * math.pi))
            grad[0] = -z / sd
            i = 1
        if self.use_outlier:
            a = self.priors.outlier_shape
            b = a + 1.0
            lu = theta[i:]
            u = np.exp(lu)
            lp += float((a * math.log(b) - math.lgamma(a) - (a + 1.0) * lu - b / u).sum())
            grad[i:] = -(a + 1.0) + b / u
        return lp, grad

    def log_prior_torch(self, theta: torch.Tensor) -> torch.Tensor:
        """:meth:`log_prior` in torch, for the reference log posterior."""
        total = torch.zeros((), dtype=torch.float64)
        i = 0
        if self.use_support:
            med, sd = self.priors.support_growth
            z = (theta[0] - math.log(med)) / sd
            total = total - 0.5 * z * z - math.log(sd * math.sqrt(2.0 * math.pi))
            i = 1
        if self.use_outlier:
            a = self.priors.outlier_shape
            b = a + 1.0
            lu = theta[i:]
            total = (
                total
                + (a * math.log(b) - math.lgamma(a) - (a + 1.0) * lu - b * torch.exp(-lu)).sum()
            )
        return total
