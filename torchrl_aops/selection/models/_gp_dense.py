"""The GP's likelihood and posterior when part of each OPE source's error is smooth.

FQE (and any estimator that reads a policy through its actions on the
dataset's states) is a function of those actions, as the kernel is: policies
that act alike are estimated alike, errors included. Independent OPE noise, the
paper's model, lets the GP average the estimates of similar policies into a
smooth fit it trusts more than it should: on the released cartpole_swingup
policies the OPE-only posterior claimed an sd of 3.09 where its error was 4.22
(RMSE, seeds 805-824), and the 90% intervals of candidates without a return
covered 0.68 of the true values. (The errors themselves are nearly uncorrelated
between nearest neighbours there, -0.1 to 0.1: the fit is too confident, not
the errors alike; a nugget widens the intervals too, at a cost in regret that
the bias share does not have, docs/design.md "Calibration: what was tried".)

Here source `s` observes `y_sk = mu_k + b_sk + eps_sk` with a bias process
`b_s ~ GP(0, r_s k)`: the value kernel `k` (without the bias constant) scaled by
`r_s`, the bias's share of the value variance, and `eps_sk` the independent
noise of before (with its per-policy multipliers and known standard errors).
The returns see `mu` alone. The observations are no longer independent given
`mu`, so they do not collapse into one pseudo-observation per policy: the
likelihood is the dense Gaussian of the OPE estimates and the policies' mean
returns (`N = |OPE estimates| + |policies with returns|` rows), times each
policy's within-return scatter. With `C` its covariance, `α = C⁻¹ (z - m)` and
`W = ααᵀ - C⁻¹`, `∂ log p / ∂C = ½ W`, mapped onto the kernel, the bias
processes and each noise variance through the policy and source of each row.

The OPE-only posterior (:class:`DenseAnchor`) is the same one the diagonal
model's :class:`~torchrl_aops.selection.models._gp_objective.Anchor` gives, so the
returns condition it alike (:func:`~torchrl_aops.selection.models._gp_objective.condition`).
With every `r_s = 0` both are the independent-noise GP (the tests check it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_triangular

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class Layout:
    """The rows of the dense system: OPE estimates by source, then the policies' mean returns."""

    policy: np.ndarray  # (N,) the policy of each row
    ope_rows: list[np.ndarray]  # per source: the rows of its estimates
    ope_policies: list[np.ndarray]  # per source: the policies it estimates
    returns: np.ndarray  # the policies with returns (rows at the end, in this order)

    @property
    def num_ope_rows(self) -> int:
        return int(sum(r.size for r in self.ope_rows))


def layout(mask: np.ndarray, count: np.ndarray) -> Layout:
    """The rows of `mask` `(M, K)` (1 where source m estimates policy k) and `count` `(K,)`."""
    pols = [np.flatnonzero(mask[s] > 0) for s in range(mask.shape[0])]
    starts = np.cumsum([0] + [p.size for p in pols])
    rows = [np.arange(starts[s], starts[s + 1]) for s in range(len(pols))]
    ret = np.flatnonzero(count > 0)
    return Layout(np.concatenate([*pols, ret]).astype(np.intp), rows, pols, ret)


def ope_covariance(kf, kern, rb, ope_var, lay: Layout) -> np.ndarray:
    """The OPE rows' covariance: `k_f` plus each source's bias process and noise."""
    o = lay.policy[: lay.num_ope_rows]
    c = kf[np.ix_(o, o)]
    for s, (rows, pols) in enumerate(zip(lay.ope_rows, lay.ope_policies, strict=True)):
        if rb[s]:
            c[np.ix_(rows, rows)] += rb[s] * kern[np.ix_(pols, pols)]
        c[rows, rows] += ope_var[s, pols]
    return c


def system(kf, kern, rb, ope_var, ret_var, data, lay: Layout):
    """The covariance `(N, N)` and the values `(N,)` of every row."""
    n_o = lay.num_ope_rows
    r = lay.returns
    c = kf[np.ix_(lay.policy, lay.policy)]
    c[:n_o, :n_o] = ope_covariance(kf, kern, rb, ope_var, lay)
    c[np.arange(n_o, c.shape[0]), np.arange(n_o, c.shape[0])] += ret_var[r] / data.count[r]
    z = np.concatenate([*(data.ope[s, p] for s, p in enumerate(lay.ope_policies)), data.rbar[r]])
    return c, z


def _segments(lay: Layout) -> list[tuple[np.ndarray, np.ndarray]]:
    """`(rows, policies)` of each source's estimates and of the returns: none repeats a policy."""
    n_o = lay.num_ope_rows
    rets = (np.arange(n_o, n_o + lay.returns.size), lay.returns)
    return [*zip(lay.ope_rows, lay.ope_policies, strict=True), rets]


def _scatter(w: np.ndarray, lay: Layout, k: int) -> np.ndarray:
    """`(k, k)` sums of `w`'s entries by the policies of its rows and columns.

    Block by block, each without a repeated policy, so a plain indexed add is
    exact (and costs `O(N^2)`, not the `np.add.at` of every entry).
    """
    g = np.zeros((k, k))
    segs = [(r, p) for r, p in _segments(lay) if r.size]
    for rows_a, pols_a in segs:
        for rows_b, pols_b in segs:
            g[np.ix_(pols_a, pols_b)] += w[np.ix_(rows_a, rows_b)]
    return g


@dataclass
class DenseLikelihood:
    """The log likelihood of every observation and its derivatives (see the module)."""

    lml: float
    g_mean: float  # ∂/∂m
    g_k: np.ndarray | None  # (K, K) ∂/∂k_f (the prior covariance with bias and nugget)
    g_kernel: np.ndarray | None  # (K, K) ∂/∂k through the bias processes (Σ_s r_s G_s)
    g_log_rb: np.ndarray | None  # (M,) ∂/∂ log r_s
    g_vope: np.ndarray | None  # (M, K) ∂/∂ OPE noise variance
    g_vret: np.ndarray | None  # (K,) ∂/∂ return variance


def likelihood(kf, kern, rb, mean, ope_var, ret_var, data, want_grad: bool):
    """:class:`DenseLikelihood` at the prior covariance `kf` and the noise of one parameter."""
    lay = layout(data.mask, data.count)
    c, z = system(kf, kern, rb, ope_var, ret_var, data, lay)
    chol, info = lapack.dpotrf(c, lower=1, clean=0, overwrite_a=0)
    if info != 0:
        return None
    resid = z - mean
    alpha = lapack.dpotrs(chol, resid, lower=1)[0]
    r = lay.returns
    n, v, m2 = data.count[r], ret_var[r], data.m2[r]
    lml = (
        -0.5 * float(resid @ alpha)
        - float(np.log(np.diag(chol)).sum())
        - 0.5 * c.shape[0] * _LOG_2PI
        # each policy's returns beyond their mean: N(r_i; mu, v) = N(rbar; mu, v/n) x these
        - float((0.5 * (n - 1.0) * (_LOG_2PI + np.log(v)) + 0.5 * np.log(n) + 0.5 * m2 / v).sum())
    )
    if not want_grad:
        return DenseLikelihood(lml, float(alpha.sum()), None, None, None, None, None)
    cinv = lapack.dpotri(chol, lower=1)[0]
    cinv = np.tril(cinv) + np.tril(cinv, -1).T
    w = 0.5 * (np.outer(alpha, alpha) - cinv)  # ∂ lml / ∂C
    k_n = kf.shape[0]
    g_k = _scatter(w, lay, k_n)
    g_kernel = np.zeros((k_n, k_n))
    g_log_rb = np.zeros(len(lay.ope_rows))
    g_vope = np.zeros_like(data.mask)
    diag = np.diag(w)
    for s, (rows, pols) in enumerate(zip(lay.ope_rows, lay.ope_policies, strict=True)):
        w_s = w[np.ix_(rows, rows)]
        g_kernel[np.ix_(pols, pols)] += rb[s] * w_s
        g_log_rb[s] = rb[s] * float((w_s * kern[np.ix_(pols, pols)]).sum())
        g_vope[s, pols] = diag[rows]
    g_vret = np.zeros(k_n)
    g_vret[r] = diag[lay.num_ope_rows :] / n - 0.5 * (n - 1.0) / v + 0.5 * m2 / v**2
    return DenseLikelihood(lml, float(alpha.sum()), g_k, g_kernel, g_log_rb, g_vope, g_vret)


class DenseAnchor:
    """The posterior given the OPE estimates alone when their errors are correlated.

    The same interface as :class:`~torchrl_aops.selection.models._gp_objective.Anchor`
    (`mu`, `var`, `columns`, `covariance`), from the dense OPE covariance: with
    `C` the OPE rows' covariance and `K_:O` the values' covariance with them,
    `mean = m + K_:O C⁻¹ (y - m)` and `Σ = K - K_:O C⁻¹ K_O:` (`O(K^3)`, kept whole).
    """

    def __init__(self, kf, kern, rb, mean, ope_var, data, jitter, cholesky_with_jitter):
        lay = layout(data.mask, np.zeros_like(data.count))
        k_n = kf.shape[0]
        self.mean = float(mean)
        o = lay.policy
        if o.size == 0:
            self.mu, self.cov = np.full(k_n, self.mean), kf.copy()
        else:
            base = ope_covariance(kf, kern, rb, ope_var, lay)
            scale = max(float(np.mean(np.diag(base))), 1e-12)

            def make(extra: float) -> np.ndarray:
                out = base.copy()
                out[np.diag_indices(o.size)] += extra
                return out

            chol, _ = cholesky_with_jitter(make, scale, jitter, o.size)
            y = np.concatenate([data.ope[s, p] for s, p in enumerate(lay.ope_policies)])
            c = lapack.dpotrs(chol, y - self.mean, lower=1)[0]
            self.mu = self.mean + kf[:, o] @ c
            a = solve_triangular(chol, kf[o, :], lower=True, check_finite=False)
            cov = kf - a.T @ a
            self.cov = 0.5 * (cov + cov.T)
        self.var = np.maximum(np.diag(self.cov).copy(), 0.0)

    @property
    def num_policies(self) -> int:
        return self.cov.shape[0]

    def columns(self, idx: np.ndarray) -> np.ndarray:
        """`(K, len(idx))` columns of the OPE-only posterior covariance."""
        return self.cov[:, np.asarray(idx, dtype=np.intp)]

    def covariance(self) -> np.ndarray:
        """The full `(K, K)` OPE-only posterior covariance."""
        return self.cov.copy()


def influence(kf, kern, rb, ope_var, ret_var, data):
    """`(own, other, ope)` absolute weights of the observations in each posterior mean.

    The `(K,)` weight of each policy's own returns and of the other policies'
    returns, and the `(M, K)` weight of each source's estimates (of every
    policy), from `K_:z C⁻¹` (see :mod:`torchrl_aops.selection.influence`).
    """
    lay = layout(data.mask, data.count)
    k_n = kf.shape[0]
    own, other = np.zeros(k_n), np.zeros(k_n)
    ope = np.zeros(data.mask.shape)
    if lay.policy.size == 0:
        return own, other, ope
    c, _ = system(kf, kern, rb, ope_var, ret_var, data, lay)
    wts = np.abs(np.linalg.solve(c, kf[:, lay.policy].T).T)  # (K, N)
    ret = wts[:, lay.num_ope_rows :]
    mine = lay.returns[None, :] == np.arange(k_n)[:, None]
    own = (ret * mine).sum(1)
    other = (ret * ~mine).sum(1)
    for s, rows in enumerate(lay.ope_rows):
        ope[s] = wts[:, rows].sum(1)
    return own, other, ope
