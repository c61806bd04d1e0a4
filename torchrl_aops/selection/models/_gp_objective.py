"""MAP objective and posterior of :class:`torchrl_aops.selection.models.gp.PolicyGP`.

The one implementation of the GP's mathematics: the log marginal likelihood
of the per-policy pseudo-observations, the hyper-parameter priors, their
gradient, and the posterior.

The refit after every observation is the hot path of a selection loop. Autograd
through ~100 small tensor operations costs ~2 ms per evaluation at K=50, so the
log posterior and its gradient are written out here in NumPy/SciPy (one
Cholesky, one inverse, a few matrix products). Everything but the prior
covariance matrix is the same for every kernel; the matrix and its own log
prior come from a *covariance term* (:mod:`~torchrl_aops.selection.models._gp_covariance`):

- :class:`DistanceCovariance`: the built-in kernels (`sigma_k^2 * shape(d / l)`),
  with analytic derivatives (the fast path);
- :class:`KernelCovariance`: any GPyTorch ``Kernel`` over policy indices, whose
  gradient is `∂/∂θ [sum(G * K(θ)) + log p(θ)]` by torch autograd, with
  `G = ∂ log p(obs) / ∂K` the matrix computed here (one autograd path over the
  same likelihood and priors).

The posterior is an OPE-only :class:`Anchor` conditioned on the returns
(:mod:`~torchrl_aops.selection.models._gp_anchor`); :func:`anchor` and :func:`posterior`
here build them from the parameter vector.

Gradients use the identities of a GP with per-observation noise `v_j`:
`∂ log p / ∂K = ½(ααᵀ - W)` with `W = (K + Λ⁻¹)⁻¹` and `α = W (y - m)`, and
`∂ log p / ∂v_j = ½[((x_j - μ̂)² + σ̂²) / v_j² - 1 / v_j]` with `μ̂, σ̂²` the
posterior mean and variance of the observed policy, summed over the
observations that share a noise parameter through the sufficient statistics.
The tests check all of it against a dense GP over every single observation
(`tests/selection/gp_reference.py`) and against finite differences.

The flat parameter vector is `[mean, kernel parameters..., log bias, log nugget (when
the model has one), log OPE bias shares (M, when the OPE errors have a bias process,
:mod:`~torchrl_aops.selection.models._gp_dense`), log OPE noise (M, when fitted), log return
noise (when fitted)]`;
the built-in kernels' parameters are `[log sigma_k^2, log lengthscale]`. The prior
covariance is the kernel plus the bias (a constant) plus the nugget `tau^2 I`: each
policy's own part of its value, which its own OPE estimates and returns see and no
other policy's observations do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import lapack

from . import _gp_dense as _dense
from ._gp_anchor import Anchor as Anchor
from ._gp_anchor import condition as condition
from ._gp_covariance import CovarianceTerm as CovarianceTerm
from ._gp_covariance import DistanceCovariance as DistanceCovariance
from ._gp_covariance import KernelCovariance as KernelCovariance
from .priors import inverse_gamma_log_density

_LOG_2PI = math.log(2.0 * math.pi)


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
    # (alpha, beta) of the nugget's inverse-gamma prior; None: the model has no nugget
    p_nugget: tuple[float, float] | None = None
    # (alpha, beta) of the prior of each OPE source's bias share r_s (models/_gp_dense.py);
    # None: independent OPE noise (the paper's model)
    p_ope_bias: tuple[float, float] | None = None

    @property
    def fit_bias(self) -> bool:
        """Whether the OPE errors have a bias process (and `theta` its log shares)."""
        return self.p_ope_bias is not None and self.ope.shape[0] > 0


def unpack(theta: np.ndarray, data: ObjectiveData, fixed: dict) -> dict:
    """Map the flat optimisation vector to named hyper-parameters."""
    p = dict(fixed)
    n = data.covariance.num_params
    p["mean"] = theta[0]
    p["kernel"] = theta[1 : 1 + n]
    p["bias"] = math.exp(theta[1 + n])
    i = 2 + n
    p["nugget"] = 0.0
    if data.p_nugget is not None:
        p["nugget"] = math.exp(theta[i])
        i += 1
    m = data.ope.shape[0]
    p["ope_bias"] = np.zeros(m)
    if data.fit_bias:
        p["ope_bias"] = np.exp(theta[i : i + m])
        i += m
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
class Noise:
    """The observation noise at one parameter vector, in standardised units."""

    p: dict
    rho: np.ndarray  # (M,) OPE noise of each source
    w: np.ndarray  # (K,) per-policy OPE-noise multipliers (1: the shared noise)
    ope_var: np.ndarray  # (M, K)
    ret_var: np.ndarray  # (K,)
    dv: np.ndarray  # (K,) d ret_var / d sigma_r^2


def noise(theta: np.ndarray, data: ObjectiveData, fixed: dict) -> Noise:
    """OPE and return noise variances of the flat parameter vector `theta`."""
    p = unpack(theta, data, fixed)
    s2r = float(p["return_noise"])
    rho = np.asarray(p["ope_noise"], dtype=np.float64)
    if data.tie:
        rho = np.full(data.ope.shape[0], s2r)
    excess = rho if (data.learn_ope or data.tie) else np.full_like(rho, 1e-6)
    k_n = data.count.shape[0]
    w = data.trust.multipliers(p["trust"], k_n) if data.trust is not None else np.ones(k_n)
    ope_var = data.known_var + excess[:, None] * w[None, :]
    ret_var, dv = return_variances(data.count, data.m2, s2r, data.hetero_alpha, data.pooled_var)
    return Noise(p, rho, w, ope_var, ret_var, dv)


def _with_bias_and_nugget(kmat: np.ndarray, p: dict) -> np.ndarray:
    """The kernel matrix plus the constant bias and the nugget on the diagonal (a new array)."""
    out = kmat + p["bias"]
    if p["nugget"]:
        out[np.diag_indices(out.shape[0])] += p["nugget"]
    return out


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
    kern: np.ndarray  # the covariance term alone (without the bias and the nugget)


def _system(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool) -> _System:
    nz = noise(theta, data, fixed)
    p = nz.p
    kern, kernel_lp = data.covariance.matrix(p["kernel"], want_grad)
    kmat = _with_bias_and_nugget(kern, p)
    n = data.count
    prec_ope = data.mask / nz.ope_var
    prec = prec_ope.sum(0) + n / nz.ret_var
    wsum = (prec_ope * data.ope).sum(0) + n * data.rbar / nz.ret_var
    seen = prec > 0
    y = np.where(seen, wsum / np.where(seen, prec, 1.0), 0.0)
    return _System(
        p,
        kernel_lp,
        kmat,
        nz.rho,
        nz.ope_var,
        nz.ret_var,
        nz.dv,
        prec_ope,
        prec,
        y,
        np.sqrt(prec),
        nz.w,
        kern,
    )


def _diagonal_likelihood(st: _System, data: ObjectiveData, want_grad: bool):
    """The independent-noise likelihood (the pseudo-observations) as a `DenseLikelihood`."""
    mean = st.p["mean"]
    kmat, ope_var, ret_var = st.kmat, st.ope_var, st.ret_var
    prec_ope, y, sq = st.prec_ope, st.y, st.sq
    n = data.count
    k_n = n.shape[0]
    b = sq[:, None] * kmat * sq[None, :]
    b[np.diag_indices(k_n)] += 1.0
    # LAPACK directly: scipy's cho_factor / cho_solve wrappers cost more than the
    # factorisation itself at K=50, and this runs about six times per observation.
    chol, info = lapack.dpotrf(b, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        return None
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
    alpha = sq * c
    if not want_grad:
        return _dense.DenseLikelihood(lml, float(alpha.sum()), None, None, None, None, None)
    binv = lapack.dpotri(chol, lower=1)[0]
    binv = np.tril(binv) + np.tril(binv, -1).T
    w = sq[:, None] * binv * sq[None, :]
    g_k = 0.5 * (np.outer(alpha, alpha) - w)
    post_mean = mean + kmat @ alpha
    # The posterior variance where there is evidence, without the O(K^3) product K W K:
    # Λ^½ Σ Λ^½ = I - B⁻¹, so Σ_kk = (1 - B⁻¹_kk) / λ_k (only these are used below).
    seen = st.prec > 0
    post_var = np.where(seen, np.maximum(1.0 - np.diag(binv), 0.0), 0.0) / np.where(
        seen, st.prec, 1.0
    )
    g_vope = (
        0.5 * data.mask * (((data.ope - post_mean) ** 2 + post_var) / ope_var**2 - 1.0 / ope_var)
    )
    scatter = data.m2 + n * (data.rbar - post_mean) ** 2 + n * post_var
    g_vret = 0.5 * (scatter / ret_var**2 - n / ret_var)
    return _dense.DenseLikelihood(lml, float(alpha.sum()), g_k, None, None, g_vope, g_vret)


def _likelihood(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool):
    """`(system, likelihood)` at `theta`: the dense one where the OPE errors have a bias."""
    st = _system(theta, data, fixed, want_grad)
    if not data.fit_bias:
        return st, _diagonal_likelihood(st, data, want_grad)
    p = st.p
    lik = _dense.likelihood(
        st.kmat, st.kern, p["ope_bias"], p["mean"], st.ope_var, st.ret_var, data, want_grad
    )
    return st, lik


def evaluate(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool = True):
    """Negative log posterior and its gradient w.r.t. `theta`."""
    st, lik = _likelihood(theta, data, fixed, want_grad)
    if lik is None:  # the Cholesky failed
        return math.inf, np.zeros_like(theta)
    p = st.p
    mean, bias = p["mean"], p["bias"]
    s2r = float(p["return_noise"])
    rho, ret_var, dv = st.rho, st.ret_var, st.dv
    n = data.count
    k_n = n.shape[0]
    lp = -0.5 * (mean / data.mean_std) ** 2 - math.log(data.mean_std) - 0.5 * _LOG_2PI
    lb, g_bias = inverse_gamma_log_density(np.array(bias), *data.p_bias, with_derivative=True)
    lp += float(st.kernel_lp + lb)
    if data.p_nugget is not None:
        ln, g_nugget = inverse_gamma_log_density(
            np.array(p["nugget"]), *data.p_nugget, with_derivative=True
        )
        lp += float(ln)
    if data.fit_bias and data.p_ope_bias is not None:  # (fit_bias: p_ope_bias is not None)
        lo, g_rb = inverse_gamma_log_density(p["ope_bias"], *data.p_ope_bias, with_derivative=True)
        lp += float(lo.sum())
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
    f = -(lik.lml + lp)
    if not want_grad:
        return f, None
    g_k, g_vope = lik.g_k, lik.g_vope
    grad = [lik.g_mean - mean / data.mean_std**2]
    grad.extend(data.covariance.gradient(g_k if lik.g_kernel is None else g_k + lik.g_kernel))
    grad.append(float(g_k.sum()) * bias + float(g_bias))
    if data.p_nugget is not None:  # the nugget adds tau^2 to the diagonal of K
        grad.append(float(np.trace(g_k)) * p["nugget"] + float(g_nugget))
    if data.fit_bias:
        grad.extend((lik.g_log_rb + g_rb).tolist())
    if data.fit_ope:
        grad.extend((rho * (g_vope * st.w[None, :]).sum(1) + g_rho).tolist())
    if data.fit_ret:
        d_s2r = float((lik.g_vret * dv).sum())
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


def _prior(theta: np.ndarray, data: ObjectiveData, fixed: dict):
    """`(noise, kernel, prior covariance)` at `theta`: the kernel, then with bias and nugget."""
    nz = noise(theta, data, fixed)
    kern, _ = data.covariance.matrix(nz.p["kernel"], False)
    return nz, kern, _with_bias_and_nugget(kern, nz.p)


def anchor(theta: np.ndarray, data: ObjectiveData, fixed: dict, jitter: float = 1e-8):
    """The OPE-only posterior of `data` at `theta` (see :class:`Anchor`).

    A :class:`~torchrl_aops.selection.models._gp_dense.DenseAnchor` where the OPE
    errors have a bias process.
    """
    nz, kern, kmat = _prior(theta, data, fixed)
    if data.fit_bias:
        return _dense.DenseAnchor(
            kmat, kern, nz.p["ope_bias"], nz.p["mean"], nz.ope_var, data, jitter
        )
    prec_ope = data.mask / nz.ope_var
    total = prec_ope.sum(0)
    seen = total > 0
    y = np.where(seen, (prec_ope * data.ope).sum(0) / np.where(seen, total, 1.0), 0.0)
    return Anchor(kmat, nz.p["mean"], total, y, jitter)


def bias_influence(theta: np.ndarray, data: ObjectiveData, fixed: dict):
    """`(own, other, ope)` observation weights of a model whose OPE errors have a bias."""
    nz, kern, kmat = _prior(theta, data, fixed)
    return _dense.influence(kmat, kern, nz.p["ope_bias"], nz.ope_var, nz.ret_var, data)


def posterior(
    theta: np.ndarray,
    data: ObjectiveData,
    fixed: dict,
    jitter: float = 1e-8,
    base: Anchor | None = None,
):
    """Posterior mean `(K,)`, variance `(K,)` and a covariance thunk, standardised units.

    `base`: the :func:`anchor` of the same `theta` and OPE data, reused (else built).
    """
    base = anchor(theta, data, fixed, jitter) if base is None else base
    nz = noise(theta, data, fixed)
    idx = np.flatnonzero(data.count > 0)
    n = data.count[idx]
    return condition(base, idx, data.rbar[idx], nz.ret_var[idx] / n, jitter)
