"""Fast MAP objective of :class:`torchrl_aops.selection.models.gp.PolicyGP` with analytic gradients.

The refit after every observation is the hot path of a selection loop. Autograd
through ~100 small tensor operations costs ~2 ms per evaluation at K=50, so the
log posterior and its gradient are written out here in NumPy/SciPy (one
Cholesky, one inverse, a few matrix products). `PolicyGP.log_posterior` (autograd)
is the reference implementation this one is tested against.

Gradients use the identities of a GP with per-observation noise `v_j`:
`∂ log p / ∂K = ½(ααᵀ - W)` with `W = (K + Λ⁻¹)⁻¹` and `α = W (y - m)`, and
`∂ log p / ∂v_j = ½[((x_j - μ̂)² + σ̂²) / v_j² - 1 / v_j]` with `μ̂, σ̂²` the
posterior mean and variance of the observed policy, summed over the
observations that share a noise parameter through the sufficient statistics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import lapack, solve_triangular
from scipy.special import gammaln

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class ObjectiveData:
    """Everything constant during one fit, in standardised units."""

    distances: np.ndarray  # (K, K)
    components: tuple[tuple[float, float], ...]  # kernel: (smoothness, weight) pairs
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
    p_out: tuple[float, float]
    p_len: tuple[float, float]
    p_bias: tuple[float, float]
    p_ope: tuple[float, float]
    p_ret: tuple[float, float]
    mean_std: float
    # (K,) pooled return variances (noise="pooled"); nan where the shared sigma_r^2 applies
    pooled_var: np.ndarray | None = None
    # per-policy OPE-noise multipliers (models/trust.py): an OPETrust, its block ends theta
    trust: Any = None


def _shape(components, r: np.ndarray):
    """Kernel `sum_c w_c k_c(r)` of scaled distance r and its derivative w.r.t. log length-scale."""
    (nu, w), *rest = components
    e, de = _matern(nu, r)
    if w != 1.0:  # a single kernel (weight 1) costs no extra pass over the (K, K) matrix
        e, de = w * e, w * de
    for nu, w in rest:
        ec, dc = _matern(nu, r)
        e += w * ec
        de += w * dc
    return e, de


def _matern(nu: float, r: np.ndarray):
    """Matérn kernel of smoothness nu (inf: RBF) and its derivative w.r.t. log length-scale."""
    if nu == 0.5:
        e = np.exp(-r)
        return e, e * r
    if nu == 1.5:
        z = math.sqrt(3.0) * r
        e = np.exp(-z)
        return (1.0 + z) * e, z * z * e
    if nu == 2.5:
        z = math.sqrt(5.0) * r
        e = np.exp(-z)
        return (1.0 + z + z * z / 3.0) * e, (z * z / 3.0) * (1.0 + z) * e
    e = np.exp(-0.5 * r * r)
    return e, r * r * e


def _ig_logpdf_and_dlog(x: np.ndarray, ab: tuple[float, float]):
    a, b = ab
    lp = a * math.log(b) - gammaln(a) - (a + 1.0) * np.log(x) - b / x
    return lp, -(a + 1.0) + b / x


def unpack(theta: np.ndarray, data: ObjectiveData, fixed: dict) -> dict:
    """Map the flat optimisation vector to named hyper-parameters."""
    p = dict(fixed)
    i = 0
    p["mean"] = theta[i]
    p["outputscale"] = math.exp(theta[i + 1])
    p["lengthscale"] = math.exp(theta[i + 2])
    p["bias"] = math.exp(theta[i + 3])
    i += 4
    m = data.ope.shape[0]
    if data.fit_ope:
        p["ope_noise"] = np.exp(theta[i : i + m])
        i += m
    if data.fit_ret:
        p["return_noise"] = math.exp(theta[i])
        i += 1
    if data.trust is not None:
        n = data.trust.num_params(data.count.shape[0])
        p["trust"] = np.asarray(theta[i : i + n])
        i += n
    return p


@dataclass
class _System:
    """The pieces of the GP system shared by the objective and the posterior."""

    p: dict
    e: np.ndarray  # kernel shape of the scaled distances
    de: np.ndarray  # its derivative w.r.t. log length-scale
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


def _system(theta: np.ndarray, data: ObjectiveData, fixed: dict) -> _System:
    p = unpack(theta, data, fixed)
    s2r = float(p["return_noise"])
    rho = np.asarray(p["ope_noise"], dtype=np.float64)
    if data.tie:
        rho = np.full(data.ope.shape[0], s2r)
    k_n = data.count.shape[0]
    e, de = _shape(data.components, data.distances / p["lengthscale"])
    kmat = p["outputscale"] * e + p["bias"]
    excess = rho if (data.learn_ope or data.tie) else np.full_like(rho, 1e-6)
    w = data.trust.multipliers(p["trust"], k_n) if data.trust is not None else np.ones(k_n)
    ope_var = data.known_var + excess[:, None] * w[None, :]
    n = data.count
    nu_dof = np.maximum(n - 1.0, 0.0)
    if data.pooled_var is not None:
        shared = np.isnan(data.pooled_var)
        dv = shared.astype(np.float64)
        ret_var = np.where(shared, s2r, data.pooled_var)
    elif data.hetero_alpha is not None:
        a = data.hetero_alpha
        # Student-t (moment-matched) variance of the returns, see PolicyGP._noise_variances.
        den = np.maximum(a + 0.5 * nu_dof - 1.0, a)
        dv = a / den
        ret_var = (a * s2r + 0.5 * data.m2) / den
    else:
        dv = np.ones(k_n)
        ret_var = np.full(k_n, s2r)
    prec_ope = data.mask / ope_var
    prec = prec_ope.sum(0) + n / ret_var
    wsum = (prec_ope * data.ope).sum(0) + n * data.rbar / ret_var
    seen = prec > 0
    y = np.where(seen, wsum / np.where(seen, prec, 1.0), 0.0)
    return _System(p, e, de, kmat, rho, ope_var, ret_var, dv, prec_ope, prec, y, np.sqrt(prec), w)


def evaluate(theta: np.ndarray, data: ObjectiveData, fixed: dict, want_grad: bool = True):
    """Negative log posterior and its gradient w.r.t. `theta`."""
    st = _system(theta, data, fixed)
    p = st.p
    mean, s2k, ell, bias = p["mean"], p["outputscale"], p["lengthscale"], p["bias"]
    s2r = float(p["return_noise"])
    e, de, kmat, rho, ope_var, ret_var, dv = (
        st.e,
        st.de,
        st.kmat,
        st.rho,
        st.ope_var,
        st.ret_var,
        st.dv,
    )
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
    lo, g_out = _ig_logpdf_and_dlog(np.array(s2k), data.p_out)
    ll, g_len = _ig_logpdf_and_dlog(np.array(ell), data.p_len)
    lb, g_bias = _ig_logpdf_and_dlog(np.array(bias), data.p_bias)
    lp += float(lo + ll + lb)
    if data.fit_ope:
        lr, g_rho = _ig_logpdf_and_dlog(rho, data.p_ope)
        lp += float(lr.sum())
    if data.fit_ret:
        ls, g_s2r = _ig_logpdf_and_dlog(np.array(s2r), data.p_ret)
        lp += float(ls)
    if data.trust is not None:
        lt, g_trust = data.trust.log_prior(p["trust"])
        lp += lt
    seen_ret = n > 0
    if data.hetero_alpha is not None and seen_ret.any():
        a = data.hetero_alpha
        bb = a * s2r
        rv = ret_var[seen_ret]
        lp += float((a * math.log(bb) - gammaln(a) - (a + 1.0) * np.log(rv) - bb / rv).sum())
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
    grad = [
        float(alpha.sum()) - mean / data.mean_std**2,
        float((g_k * e).sum()) * s2k + float(g_out),
        float((g_k * de).sum()) * s2k + float(g_len),
        float(g_k.sum()) * bias + float(g_bias),
    ]
    g_vope = (
        0.5 * data.mask * (((data.ope - post_mean) ** 2 + post_var) / ope_var**2 - 1.0 / ope_var)
    )
    w = st.w
    if data.fit_ope:
        grad.extend((rho * (g_vope * w[None, :]).sum(1) + g_rho).tolist())
    if data.fit_ret:
        scatter = data.m2 + n * (data.rbar - post_mean) ** 2 + n * post_var
        g_vret = 0.5 * (scatter / ret_var**2 - n / ret_var)
        d_s2r = float((g_vret * dv).sum())
        if data.tie:
            d_s2r += float((g_vope * w[None, :]).sum())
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
    st = _system(theta, data, fixed)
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
