"""The OPE-only posterior of :class:`~torchrl_aops.selection.models.gp.PolicyGP`, and its update.

An :class:`Anchor` is the posterior given the OPE estimates alone, at fixed
hyper-parameters; :func:`condition` conditions it on the policies' return means
in `O(K |R|^2)` (exact), so one anchor serves every step until the next refit.
:func:`~torchrl_aops.selection.models._gp_objective.anchor` builds one from the
model's parameters.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack, solve_triangular

# Below this relative evidence `lambda_k K_kk` the identity `(1 - B⁻¹_kk) / lambda_k` loses
# digits to cancellation, and the variance is computed from its definition instead.
_IDENTITY_MIN_EVIDENCE = 1e-6


def _cholesky_with_jitter(make, scale_diag: float, jitter: float, size: int):
    """`make(extra)` for growing diagonal jitter until its Cholesky succeeds: `(chol, extra)`."""
    for attempt in range(6):
        extra = 0.0 if attempt == 0 else jitter * 100.0 ** (attempt - 1) * scale_diag
        chol, info = lapack.dpotrf(make(extra), lower=1, clean=1, overwrite_a=1)
        if info == 0:
            return chol, extra
    raise np.linalg.LinAlgError(
        "Cholesky of the GP system failed even with jitter; the distance matrix may be far "
        "from a valid metric for this kernel (try kernel='matern12')."
    )


class Anchor:
    """The posterior given the OPE estimates alone, at fixed hyper-parameters.

    The returns of policy `k` enter the model as one more Gaussian observation
    of `mu_k` (their mean, of variance `v_k / n_k`), so the full posterior is
    this one conditioned on the `|R|` return means: `O(K |R|^2)` per update
    instead of a new `O(K^3)` factorisation, and exact. The OPE part depends
    only on the hyper-parameters, so one anchor serves every step until the
    next refit (and every "kriging believer" fantasy of a batch).

    With `O` the policies that have an OPE estimate and `S = Λ_O^½` their
    OPE precisions' square roots, `B = I + S K_OO S = L Lᵀ`:
    `mean = m + K_:O S B⁻¹ S (y_O - m)`, `Σ = K - K_:O S B⁻¹ S K_O:`.

    Args:
        kmat: `(K, K)` prior covariance with the bias (jitter is added here if needed).
        mean: the prior mean.
        prec_ope: `(K,)` total OPE precision of each policy (0: no estimate).
        y_ope: `(K,)` precision-weighted mean OPE estimate (any value where 0).
        jitter: relative diagonal jitter tried first when a Cholesky fails.
    """

    def __init__(self, kmat, mean: float, prec_ope, y_ope, jitter: float = 1e-8):
        k_n = kmat.shape[0]
        self.mean = float(mean)
        self.obs = np.flatnonzero(prec_ope > 0)
        o = self.obs
        self.sq = np.sqrt(prec_ope[o])
        scale_diag = max(float(np.mean(np.diag(kmat))), 1e-12)
        every = o.size == k_n  # then no (K, K) copies
        k_oo = kmat if every else kmat[np.ix_(o, o)]

        def system(extra: float) -> np.ndarray:
            b = self.sq[:, None] * k_oo * self.sq[None, :]
            b[np.diag_indices(o.size)] += 1.0 + extra * self.sq**2
            return b

        if o.size:
            self.chol, extra = _cholesky_with_jitter(system, scale_diag, jitter, o.size)
        else:
            self.chol, extra = np.zeros((0, 0)), 0.0
        if extra:
            kmat = kmat + extra * np.eye(k_n)
        self.kmat = kmat
        self.k_o = kmat if every else kmat[o]  # (|O|, K)
        diag = np.diag(kmat).copy()
        self.mu = np.full(k_n, self.mean)
        if o.size:
            c = lapack.dpotrs(self.chol, self.sq * (y_ope[o] - self.mean), lower=1)[0]
            self.mu += (self.sq * c) @ self.k_o
        var = diag.copy()
        if o.size:
            linv = lapack.dtrtri(self.chol, lower=1)[0]  # lower (chol's upper part is 0)
            evidence = prec_ope[o] * diag[o]
            ok = evidence >= _IDENTITY_MIN_EVIDENCE
            # Position in O of each policy whose columns use the identity (-1: the others).
            self._at_obs = np.full(k_n, -1)
            self._at_obs[o[ok]] = np.flatnonzero(ok)
            binv_diag = np.einsum("ij,ij->j", linv, linv)  # diag(B⁻¹), one pass
            var[o[ok]] = np.maximum(1.0 - binv_diag[ok], 0.0) / prec_ope[o[ok]]
            rest = np.setdiff1d(np.arange(k_n), o[ok], assume_unique=True)
            if rest.size:
                v = linv @ (self.sq[:, None] * self.k_o[:, rest])
                var[rest] = diag[rest] - (v * v).sum(0)
            del linv
        else:
            self._at_obs = np.full(k_n, -1)
        self.var = np.maximum(var, 0.0)
        # Columns of the covariance computed so far, in a buffer that doubles when full.
        self._pos: dict[int, int] = {}
        self._buf = np.empty((k_n, 0))

    @property
    def num_policies(self) -> int:
        return self.kmat.shape[0]

    def columns(self, idx: np.ndarray) -> np.ndarray:
        """`(K, len(idx))` columns of the OPE-only posterior covariance (cached)."""
        missing = list(dict.fromkeys(int(j) for j in idx if int(j) not in self._pos))
        if missing:
            cols = self.kmat[:, missing].copy()
            if self.obs.size:
                # Where policy j has OPE evidence, `Σ S = K_:O S B⁻¹` gives its column without
                # the cancellation of `K - K S B⁻¹ S K` (whose terms nearly cancel when the
                # OPE estimate is precise); elsewhere the difference is accurate.
                at = self._at_obs[missing]
                direct = at >= 0
                if direct.any():
                    j_o = at[direct]
                    rhs = np.zeros((self.obs.size, j_o.size))
                    rhs[j_o, np.arange(j_o.size)] = 1.0
                    u = lapack.dpotrs(self.chol, rhs, lower=1)[0]
                    cols[:, direct] = (self.k_o.T @ (self.sq[:, None] * u)) / self.sq[j_o]
                if (~direct).any():
                    m = [j for j, d in zip(missing, direct, strict=True) if not d]
                    rhs = self.sq[:, None] * self.k_o[:, m]
                    x = lapack.dpotrs(self.chol, rhs, lower=1)[0]
                    cols[:, ~direct] -= self.k_o.T @ (self.sq[:, None] * x)
            used = len(self._pos)
            if used + len(missing) > self._buf.shape[1]:
                grown = np.empty(
                    (self.num_policies, max(2 * self._buf.shape[1], used + len(missing), 8))
                )
                grown[:, :used] = self._buf[:, :used]
                self._buf = grown
            self._buf[:, used : used + len(missing)] = cols
            for n, j in enumerate(missing):
                self._pos[j] = used + n
        return self._buf[:, [self._pos[int(j)] for j in idx]]

    def covariance(self) -> np.ndarray:
        """The full `(K, K)` OPE-only posterior covariance (`O(K^3)`)."""
        if not self.obs.size:
            return self.kmat.copy()
        v = solve_triangular(self.chol, self.sq[:, None] * self.k_o, lower=True, check_finite=False)
        return self.kmat - v.T @ v


def condition(anchor: Anchor, idx: np.ndarray, values: np.ndarray, variances: np.ndarray, jitter):
    """Condition an anchor on observations `values` (variances `variances`) of policies `idx`.

    Returns:
        posterior mean `(K,)`, variance `(K,)` and a thunk of the covariance `(K, K)`.
    """
    if idx.size == 0:
        return anchor.mu.copy(), anchor.var.copy(), anchor.covariance
    cols = anchor.columns(idx)  # (K, R)
    g_base = cols[idx]
    scale_diag = max(float(np.mean(np.abs(np.diag(g_base)) + variances)), 1e-12)

    def system(extra: float) -> np.ndarray:
        g = 0.5 * (g_base + g_base.T)
        g[np.diag_indices(idx.size)] += variances + extra
        return g

    chol, _ = _cholesky_with_jitter(system, scale_diag, jitter, idx.size)
    c = lapack.dpotrs(chol, values - anchor.mu[idx], lower=1)[0]
    mean = anchor.mu + cols @ c
    q = solve_triangular(chol, cols.T, lower=True, check_finite=False)  # (R, K)
    var = np.maximum(anchor.var - (q * q).sum(0), 0.0)

    def covariance() -> np.ndarray:
        cov = anchor.covariance() - q.T @ q
        return 0.5 * (cov + cov.T)

    return mean, var, covariance
