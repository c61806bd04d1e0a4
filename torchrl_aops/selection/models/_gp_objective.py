"""MAP objective and posterior of :class:`torchrl_aops.selection.models.gp.PolicyGP`.

The one implementation of the GP's mathematics: the log marginal likelihood
of the per-policy pseudo-observations, the hyper-parameter priors, their
gradient, and the posterior.

The refit after every observation is the hot path of a selection loop. Autograd
through ~100 small tensor operations costs ~2 ms per evaluation at K=50, so the
log posterior and its gradient are written out here in NumPy/SciPy (one
Cholesky, one inverse, a few matrix products). Everything but the prior
covariance matrix is the same for every kernel; the matrix and its own log
prior come from a *covariance term*:

- :class:`DistanceCovariance`: the built-in kernels (`sigma_k^2 * shape(d / l)`),
  with analytic derivatives (the fast path);
- :class:`KernelCovariance`: any GPyTorch ``Kernel`` over policy indices, whose
  gradient is `∂/∂θ [sum(G * K(θ)) + log p(θ)]` by torch autograd, with
  `G = ∂ log p(obs) / ∂K` the matrix computed here (one autograd path over the
  same likelihood and priors).

Gradients use the identities of a GP with per-observation noise `v_j`:
`∂ log p / ∂K = ½(ααᵀ - W)` with `W = (K + Λ⁻¹)⁻¹` and `α = W (y - m)`, and
`∂ log p / ∂v_j = ½[((x_j - μ̂)² + σ̂²) / v_j² - 1 / v_j]` with `μ̂, σ̂²` the
posterior mean and variance of the observed policy, summed over the
observations that share a noise parameter through the sufficient statistics.
The tests check all of it against a dense GP over every single observation
(`tests/selection/gp_reference.py`) and against finite differences.

The flat parameter vector is `[mean, kernel parameters..., log bias, log OPE
noise (M, when fitted), log return noise (when fitted)]`; the built-in kernels'
parameters are `[log sigma_k^2, log lengthscale]`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import gpytorch
import numpy as np
import torch
from scipy.linalg import lapack, solve_triangular

from .kernels import shape_and_derivative
from .priors import inverse_gamma_log_density

_LOG_2PI = math.log(2.0 * math.pi)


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
        e, de = shape_and_derivative(self.components, self.distances / ell)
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
    """

    def __init__(self, kernel: gpytorch.kernels.Kernel, num_policies: int):
        self.kernel = kernel
        self.params = [p for p in kernel.parameters() if p.requires_grad]
        self.num_params = sum(p.numel() for p in self.params)
        self.x = torch.arange(num_policies, dtype=torch.float64).unsqueeze(-1)
        self._graph = None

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
        k, lp = self._graph
        target = (k * torch.from_numpy(g_k).to(k)).sum() + lp
        grads = torch.autograd.grad(target, self.params, allow_unused=True)
        out = [
            torch.zeros(p.numel(), dtype=torch.float64) if g is None else g.reshape(-1).double()
            for p, g in zip(self.params, grads, strict=True)
        ]
        return torch.cat(out).tolist() if out else []


@dataclass
class ObjectiveData:
    """Everything constant during one fit, in standardised units."""

    covariance: CovarianceTerm  # the prior covariance without the bias
    ope: np.ndarray  # (M, K), 0 where missing
    mask: np.ndarray  # (M, K) float, 1 where present
    known_var: np.ndarray  # (M, K) known OPE variances (0 if none)
    count: np.ndarray  # (K,)
    rbar: np.ndarray  # (K,)
    m2: np.ndarray  # (K,)
    hetero_alpha: float | None  # shape of the per-policy variance prior, None = homoscedastic
    tie: bool
    learn_ope: bool  # learn the OPE noise (else fixed tiny excess over known variances)
    fit_ope: bool
    fit_ret: bool
    # priors: (alpha, beta) of inverse gammas; mean prior std
    p_bias: tuple[float, float]
    p_ope: tuple[float, float]
    p_ret: tuple[float, float]
    mean_std: float
    # (K,) pooled return variances (noise="pooled"); nan where the shared sigma_r^2 applies
    pooled_var: np.ndarray | None = None
    # per-policy OPE-noise multipliers (models/trust.py): an OPETrust, its block ends theta
    trust: Any = None


def unpack(theta: np.ndarray, data: ObjectiveData, fixed: dict) -> dict:
    """Map the flat optimisation vector to named hyper-parameters."""
    p = dict(fixed)
    n = data.covariance.num_params
    p["mean"] = theta[0]
    p["kernel"] = theta[1 : 1 + n]
    p["bias"] = math.exp(theta[1 + n])
    i = 2 + n
    m = data.ope.shape[0]
    if data.fit_ope:
        p["ope_noise"] = np.exp(theta[i : i + m])
        i += m
    if data.fit_ret:
        p["return_noise"] = math.exp(theta[i])
        i += 1
    if data.trust is not None:
        n_trust = data.trust.num_params(data.count.shape[0])
        p["trust"] = np.asarray(theta[i : i + n_trust])
        i += n_trust
    return p


def return_variances(count, m2, s2r: float, hetero_alpha: float | None, pooled_var):
    """`(K,)` per-policy return variances and their derivative w.r.t. the shared `sigma_r^2`.

    Pooled (`pooled_var` not None): the pooled variance, `sigma_r^2` where it is
    nan. Heteroscedastic: the variance of the returns' Student-t marginal
    (moment matched), `(alpha sigma_r^2 + m2 / 2) / max(alpha + nu/2 - 1, alpha)`
    with `nu = n - 1`, not the plug-in `1/E[1/v]`: a few lucky returns of an
    erratic policy stay uncertain. Homoscedastic: `sigma_r^2`.
    """
    k_n = count.shape[0]
    if pooled_var is not None:
        shared = np.isnan(pooled_var)
        return np.where(shared, s2r, pooled_var), shared.astype(np.float64)
    if hetero_alpha is not None:
        a = hetero_alpha
        nu_dof = np.maximum(count - 1.0, 0.0)
        den = np.maximum(a + 0.5 * nu_dof - 1.0, a)
        return (a * s2r + 0.5 * m2) / den, a / den
    return np.full(k_n, s2r), np.ones(k_n)


@dataclass
class _System:
    """The pieces of the GP system shared by the objective and the posterior."""

    p: dict
    kernel_lp: float  # log prior of the covariance term's parameters
    kmat: np.ndarray
    rho: np.ndarray
    ope_var: np.ndarray
    ret_var: np.ndarray
    dv: np.ndarray  # d ret_var / d sigma_r^2
    prec_ope: np.ndarray
    prec: np.ndarray
    y: np.ndarray
    sq: np.ndarray
    w: np.ndarray  # (K,) per-policy OPE-noise multipliers (1: the shared noise)


def _system(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool) -> _System:
    p = unpack(theta, data, fixed)
    s2r = float(p["return_noise"])
    rho = np.asarray(p["ope_noise"], dtype=np.float64)
    if data.tie:
        rho = np.full(data.ope.shape[0], s2r)
    kmat, kernel_lp = data.covariance.matrix(p["kernel"], want_grad)
    kmat = kmat + p["bias"]
    excess = rho if (data.learn_ope or data.tie) else np.full_like(rho, 1e-6)
    k_n = data.count.shape[0]
    w = data.trust.multipliers(p["trust"], k_n) if data.trust is not None else np.ones(k_n)
    ope_var = data.known_var + excess[:, None] * w[None, :]
    n = data.count
    ret_var, dv = return_variances(n, data.m2, s2r, data.hetero_alpha, data.pooled_var)
    prec_ope = data.mask / ope_var
    prec = prec_ope.sum(0) + n / ret_var
    wsum = (prec_ope * data.ope).sum(0) + n * data.rbar / ret_var
    seen = prec > 0
    y = np.where(seen, wsum / np.where(seen, prec, 1.0), 0.0)
    return _System(
        p, kernel_lp, kmat, rho, ope_var, ret_var, dv, prec_ope, prec, y, np.sqrt(prec), w
    )


def evaluate(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool = True):
    """Negative log posterior and its gradient w.r.t. `theta`."""
    st = _system(theta, data, fixed, want_grad)
    p = st.p
    mean, bias = p["mean"], p["bias"]
    s2r = float(p["return_noise"])
    kmat, rho, ope_var, ret_var, dv = st.kmat, st.rho, st.ope_var, st.ret_var, st.dv
    prec_ope, y, sq = st.prec_ope, st.y, st.sq
    n = data.count
    k_n = n.shape[0]
    b = sq[:, None] * kmat * sq[None, :]
    b[np.diag_indices(k_n)] += 1.0
    # LAPACK directly: scipy's cho_factor / cho_solve wrappers cost more than the
    # factorisation itself at K=50, and this runs about six times per observation.
    chol, info = lapack.dpotrf(b, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        return math.inf, np.zeros_like(theta)
    av = sq * (y - mean)
    c = lapack.dpotrs(chol, av, lower=1)[0]
    q = (prec_ope * (data.ope - y) ** 2).sum(0) + (data.m2 + n * (data.rbar - y) ** 2) / ret_var
    num_obs = data.mask.sum() + n.sum()
    logv = (data.mask * np.log(ope_var)).sum() + (n * np.log(ret_var)).sum()
    lml = (
        -0.5 * float(av @ c)
        - float(np.log(np.diag(chol)).sum())
        - 0.5 * num_obs * _LOG_2PI
        - 0.5 * logv
        - 0.5 * float(q.sum())
    )
    lp = -0.5 * (mean / data.mean_std) ** 2 - math.log(data.mean_std) - 0.5 * _LOG_2PI
    lb, g_bias = inverse_gamma_log_density(np.array(bias), *data.p_bias, with_derivative=True)
    lp += float(st.kernel_lp + lb)
    if data.fit_ope:
        lr, g_rho = inverse_gamma_log_density(rho, *data.p_ope, with_derivative=True)
        lp += float(lr.sum())
    if data.fit_ret:
        ls, g_s2r = inverse_gamma_log_density(np.array(s2r), *data.p_ret, with_derivative=True)
        lp += float(ls)
    if data.trust is not None:
        lt, g_trust = data.trust.log_prior(p["trust"])
        lp += lt
    seen_ret = n > 0
    if data.hetero_alpha is not None and seen_ret.any():
        # The per-policy variances' own prior, IG(alpha, alpha * sigma_r^2).
        a = data.hetero_alpha
        lp += float(inverse_gamma_log_density(ret_var[seen_ret], a, a * s2r).sum())
    f = -(lml + lp)
    if not want_grad:
        return f, None
    alpha = sq * c
    binv = lapack.dpotri(chol, lower=1)[0]
    binv = np.tril(binv) + np.tril(binv, -1).T
    w = sq[:, None] * binv * sq[None, :]
    g_k = 0.5 * (np.outer(alpha, alpha) - w)
    kw = kmat @ w
    post_mean = mean + kmat @ alpha
    post_var = np.maximum(np.diag(kmat) - np.einsum("ij,ij->i", kw, kmat), 0.0)
    grad = [float(alpha.sum()) - mean / data.mean_std**2]
    grad.extend(data.covariance.gradient(g_k))
    grad.append(float(g_k.sum()) * bias + float(g_bias))
    g_vope = (
        0.5 * data.mask * (((data.ope - post_mean) ** 2 + post_var) / ope_var**2 - 1.0 / ope_var)
    )
    if data.fit_ope:
        grad.extend((rho * (g_vope * st.w[None, :]).sum(1) + g_rho).tolist())
    if data.fit_ret:
        scatter = data.m2 + n * (data.rbar - post_mean) ** 2 + n * post_var
        g_vret = 0.5 * (scatter / ret_var**2 - n / ret_var)
        d_s2r = float((g_vret * dv).sum())
        if data.tie:
            d_s2r += float((g_vope * st.w[None, :]).sum())
        if data.hetero_alpha is not None and seen_ret.any():
            a = data.hetero_alpha
            rv, dvs = ret_var[seen_ret], dv[seen_ret]
            d_s2r += float((a / s2r - (a + 1.0) / rv * dvs - a / rv + a * s2r / rv**2 * dvs).sum())
        grad.append(d_s2r * s2r + float(g_s2r))
    if data.trust is not None:
        excess = rho if (data.learn_ope or data.tie) else np.full_like(rho, 1e-6)
        grad_w = (g_vope * excess[:, None]).sum(0)
        grad.extend((data.trust.gradient(p["trust"], k_n, grad_w) + g_trust).tolist())
    return f, -np.asarray(grad)


def posterior(theta: np.ndarray, data: ObjectiveData, fixed: dict, jitter: float = 1e-8):
    """Posterior mean `(K,)`, variance `(K,)` and a covariance thunk, standardised units."""
    st = _system(theta, data, fixed, want_grad=False)
    mean, kmat, y, sq = st.p["mean"], st.kmat, st.y, st.sq
    k_n = kmat.shape[0]
    scale_diag = max(float(np.mean(np.diag(kmat))), 1e-12)
    for attempt in range(6):
        kj = (
            kmat
            if attempt == 0
            else kmat + jitter * 100.0 ** (attempt - 1) * scale_diag * np.eye(k_n)
        )
        b = sq[:, None] * kj * sq[None, :]
        b[np.diag_indices(k_n)] += 1.0
        chol, info = lapack.dpotrf(b, lower=1, clean=1, overwrite_a=1)
        if info == 0:
            break
    else:
        raise np.linalg.LinAlgError(
            "Cholesky of the GP system failed even with jitter; the distance matrix may be far "
            "from a valid metric for this kernel (try kernel='matern12')."
        )
    kmat = kj
    c = lapack.dpotrs(chol, sq * (y - mean), lower=1)[0]
    post_mean = mean + kmat @ (sq * c)
    v = solve_triangular(chol, sq[:, None] * kmat, lower=True, check_finite=False)
    var = np.maximum(np.diag(kmat) - np.einsum("ij,ij->j", v, v), 0.0)

    def covariance() -> np.ndarray:
        cov = kmat - v.T @ v
        return 0.5 * (cov + cov.T)

    return post_mean, var, covariance
