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
model's :class:`~torchrl_aops.selection.models._gp_anchor.Anchor` gives, so the
returns condition it alike (:func:`~torchrl_aops.selection.models._gp_anchor.condition`).
With every `r_s = 0` both are the independent-noise GP (the tests check it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_triangular

from ._gp_anchor import _cholesky_with_jitter

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class Segment:
    """Consecutive rows of the dense system (`rows`, a slice) and the policy of each.

    No policy repeats within a segment (one source's estimates, or the returns), so a
    block between two segments adds into a `(K, K)` matrix with a plain indexed add.
    """

    rows: slice
    policies: np.ndarray
    full: bool  # the policies are 0..K-1 in order: index with `:` (views, no copies)

    def index(self):
        return slice(None) if self.full else self.policies


@dataclass
class Layout:
    """The rows of the dense system: OPE estimates by source, then the policies' mean returns."""

    sources: list[Segment]  # per source: the rows of its estimates
    returns: Segment  # the policies with returns (the last rows)

    @property
    def segments(self) -> list[Segment]:
        return [s for s in (*self.sources, self.returns) if s.policies.size]

    @property
    def num_ope_rows(self) -> int:
        return self.returns.rows.start

    @property
    def size(self) -> int:
        return self.returns.rows.stop


def layout(mask: np.ndarray, count: np.ndarray) -> Layout:
    """The rows of `mask` `(M, K)` (1 where source m estimates policy k) and `count` `(K,)`."""
    k = mask.shape[1]
    segs, start = [], 0
    for pols in [
        *(np.flatnonzero(mask[s] > 0) for s in range(mask.shape[0])),
        np.flatnonzero(count > 0),
    ]:
        segs.append(Segment(slice(start, start + pols.size), pols, pols.size == k))
        start += pols.size
    return Layout(segs[:-1], segs[-1])


def _block(mat: np.ndarray, a: Segment, b: Segment) -> np.ndarray:
    """`mat[a.policies][:, b.policies]`, a view where both are every policy."""
    if a.full and b.full:
        return mat
    if a.full:
        return mat[:, b.policies]
    if b.full:
        return mat[a.policies]
    return mat[np.ix_(a.policies, b.policies)]


def _add_block(g: np.ndarray, a: Segment, b: Segment, block: np.ndarray) -> None:
    """`g[a.policies][:, b.policies] += block` (in place)."""
    if a.full and b.full:
        g += block
    elif a.full:
        g[:, b.policies] += block
    elif b.full:
        g[a.policies] += block
    else:
        g[np.ix_(a.policies, b.policies)] += block


def _add_diagonal(c: np.ndarray, rows: slice, values: np.ndarray) -> None:
    i = np.arange(rows.start, rows.stop)
    c[i, i] += values


def system(kf, kern, rb, ope_var, ret_var, data, lay: Layout):
    """The covariance `(N, N)` and the values `(N,)` of every row.

    `kf` plus, within each source, its bias process and its noise, and the returns'
    variance `v_k / n_k` on their diagonal.
    """
    c = np.empty((lay.size, lay.size))
    segs = lay.segments
    for a in segs:
        for b in segs:
            c[a.rows, b.rows] = _block(kf, a, b)
    for s, seg in enumerate(lay.sources):
        if seg.policies.size:
            if rb[s]:
                c[seg.rows, seg.rows] += rb[s] * _block(kern, seg, seg)
            _add_diagonal(c, seg.rows, ope_var[s, seg.policies])
    r = lay.returns.policies
    _add_diagonal(c, lay.returns.rows, ret_var[r] / data.count[r])
    z = np.concatenate(
        [*(data.ope[s, g.policies] for s, g in enumerate(lay.sources)), data.rbar[r]]
    )
    return c, z


def _scatter(w: np.ndarray, lay: Layout, k: int) -> np.ndarray:
    """`(k, k)` sums of `w`'s entries by the policies of its rows and columns."""
    g = np.zeros((k, k))
    segs = lay.segments
    for a in segs:
        for b in segs:
            _add_block(g, a, b, w[a.rows, b.rows])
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
    chol, info = lapack.dpotrf(c, lower=1, clean=0, overwrite_a=1)
    if info != 0:
        return None
    resid = z - mean
    alpha = lapack.dpotrs(chol, resid, lower=1)[0]
    r = lay.returns.policies
    n, v, m2 = data.count[r], ret_var[r], data.m2[r]
    lml = (
        -0.5 * float(resid @ alpha)
        - float(np.log(np.diag(chol)).sum())
        - 0.5 * lay.size * _LOG_2PI
        # each policy's returns beyond their mean: N(r_i; mu, v) = N(rbar; mu, v/n) x these
        - float((0.5 * (n - 1.0) * (_LOG_2PI + np.log(v)) + 0.5 * np.log(n) + 0.5 * m2 / v).sum())
    )
    if not want_grad:
        return DenseLikelihood(lml, float(alpha.sum()), None, None, None, None, None)
    # ∂ lml / ∂C = ½ (ααᵀ - C⁻¹), from the lower triangle of dpotri's C⁻¹ (in place)
    w = lapack.dpotri(chol, lower=1, overwrite_c=1)[0]
    w = np.tril(w)
    w += np.tril(w, -1).T
    w -= np.outer(alpha, alpha)
    w *= -0.5
    k_n = kf.shape[0]
    g_k = _scatter(w, lay, k_n)
    g_kernel = np.zeros((k_n, k_n))
    g_log_rb = np.zeros(len(lay.sources))
    g_vope = np.zeros_like(data.mask)
    diag = np.diag(w)
    for s, seg in enumerate(lay.sources):
        if not seg.policies.size:
            continue
        w_s = w[seg.rows, seg.rows]
        _add_block(g_kernel, seg, seg, rb[s] * w_s)
        g_log_rb[s] = rb[s] * float(np.vdot(w_s, _block(kern, seg, seg)))
        g_vope[s, seg.policies] = diag[seg.rows]
    g_vret = np.zeros(k_n)
    g_vret[r] = diag[lay.returns.rows] / n - 0.5 * (n - 1.0) / v + 0.5 * m2 / v**2
    return DenseLikelihood(lml, float(alpha.sum()), g_k, g_kernel, g_log_rb, g_vope, g_vret)


class DenseAnchor:
    """The posterior given the OPE estimates alone when their errors are correlated.

    The same interface as :class:`~torchrl_aops.selection.models._gp_anchor.Anchor`
    (`mu`, `var`, `columns`, `covariance`), from the dense OPE covariance: with
    `C` the OPE rows' covariance and `K_:O` the values' covariance with them,
    `mean = m + K_:O C⁻¹ (y - m)` and `Σ = K - K_:O C⁻¹ K_O:` (`O(K^3)`, kept whole).
    """

    def __init__(self, kf, kern, rb, mean, ope_var, data, jitter):
        lay = layout(data.mask, np.zeros_like(data.count))
        k_n = kf.shape[0]
        self.mean = float(mean)
        if lay.size == 0:
            self.mu, self.cov = np.full(k_n, self.mean), kf.copy()
        else:
            base, y = system(kf, kern, rb, ope_var, np.ones(k_n), data, lay)
            scale = max(float(np.mean(np.diag(base))), 1e-12)

            def make(extra: float) -> np.ndarray:
                out = base.copy()
                out[np.diag_indices(lay.size)] += extra
                return out

            chol, _ = _cholesky_with_jitter(make, scale, jitter, lay.size)
            kz = _columns(kf, lay)  # (K, N)
            c = lapack.dpotrs(chol, y - self.mean, lower=1)[0]
            self.mu = self.mean + kz @ c
            a = solve_triangular(chol, kz.T, lower=True, check_finite=False)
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


def _columns(kf: np.ndarray, lay: Layout) -> np.ndarray:
    """`(K, N)` covariance of the values with every row (`kf` itself for one full source)."""
    segs = lay.segments
    if len(segs) == 1 and segs[0].full:
        return kf
    return np.concatenate([kf[:, g.index()] for g in segs], axis=1)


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
    if lay.size == 0:
        return own, other, ope
    c, _ = system(kf, kern, rb, ope_var, ret_var, data, lay)
    wts = np.abs(np.linalg.solve(c, _columns(kf, lay).T).T)  # (K, N)
    ret = wts[:, lay.returns.rows]
    mine = lay.returns.policies[None, :] == np.arange(k_n)[:, None]
    own = (ret * mine).sum(1)
    other = (ret * ~mine).sum(1)
    for s, seg in enumerate(lay.sources):
        ope[s] = wts[:, seg.rows].sum(1)
    return own, other, ope
