"""Per-policy return variances: kernel pooling (``noise="pooled"``) and empirical Bayes
(``noise="heteroscedastic"``).

Returns of different policies are not equally noisy: on the released
cartpole_swingup set the per-policy standard deviation of the episodic return
ranges from 0.02 to 8.8, and the best policies are the steadiest. One shared
noise variance (the paper's model) makes a policy's mean look as uncertain
after ten steady returns as after ten erratic ones.

Each policy's variance gets an inverse-gamma prior `v_k ~ IG(alpha, beta)`
shared by all policies, with `beta / alpha` the GP's shared return noise
`sigma_r^2`; the shape `alpha` (how much policies differ in noise) is fitted
here by maximising the marginal likelihood of the within-policy scatters `S_k`
(with `nu_k = n_k - 1` degrees of freedom, the mean's own degree going to the GP),

    log p(S_k | alpha, beta) = alpha log beta - log Γ(alpha) + log Γ(alpha + nu_k/2)
                               - (alpha + nu_k/2) log(beta + S_k/2) + const,

under a weak log-normal hyper-prior. :class:`torchrl_aops.selection.models.gp.PolicyGP` then gives
each policy the variance of its returns' Student-t marginal,
`(beta + S_k/2) / max(alpha + nu_k/2 - 1, alpha)`: a policy observed once
keeps `beta/alpha`, a steady policy earns a small variance after a few
returns, and two or three lucky returns of an erratic policy do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from scipy.special import gammaln

from ...errors import ArgumentError

__all__ = ["VariancePrior", "fit_variance_prior", "pooled_variances", "pooling_weights"]


@dataclass(frozen=True)
class VariancePrior:
    """The shared `IG(alpha, beta)` prior of the per-policy return variances."""

    alpha: float
    beta: float

    @property
    def typical(self) -> float:
        """`beta / alpha`: the variance assigned to a policy with one return."""
        return self.beta / self.alpha


def fit_variance_prior(
    count: torch.Tensor,
    m2: torch.Tensor,
    typical: float,
    *,
    alpha_mode: float = 1.0,
    alpha_spread: float = 1.0,
    init: float | None = None,
    max_iter: int = 50,
) -> VariancePrior:
    """Empirical-Bayes fit of the shape `alpha` of the shared variance prior.

    The prior's typical variance `beta / alpha` is the model's shared return
    noise `typical` (fitted by the GP's marginal likelihood, which also sees
    how far returns fall from the OPE estimates and from similar policies); the
    shape, i.e. how much policies differ in noise, is fitted here from the
    within-policy scatter.

    Args:
        count: `(K,)` returns per policy.
        m2: `(K,)` sum of squared deviations of each policy's returns.
        typical: `beta / alpha`, the variance of a policy observed once.
        alpha_mode: centre of the log-normal hyper-prior on `alpha`.
        alpha_spread: its standard deviation in log space.
        init: warm start for `alpha`.
        max_iter: iterations of the bounded scalar search.

    Returns:
        The fitted :class:`VariancePrior`.

    Examples:
        >>> import torch
        >>> count = torch.tensor([5.0, 5.0, 5.0, 5.0])
        >>> steady = fit_variance_prior(count, torch.tensor([4.0, 4.1, 3.9, 4.0]), typical=1.0)
        >>> spread = fit_variance_prior(count, torch.tensor([0.01, 30.0, 0.1, 8.0]), typical=1.0)
        >>> steady.alpha > spread.alpha
        True
    """
    nu = (count - 1.0).clamp_min(0.0).double().numpy()
    s = m2.double().clamp_min(0.0).numpy()
    keep = nu > 0
    alpha0 = alpha_mode if init is None else init
    if not keep.any():
        return VariancePrior(alpha0, alpha0 * typical)
    half, s = 0.5 * nu[keep], s[keep]
    m = max(float(typical), 1e-12)
    la0 = math.log(alpha_mode)

    def negative_log_posterior(log_a: float) -> float:
        a = math.exp(log_a)
        b = a * m
        ll = (
            a * math.log(b) - gammaln(a) + gammaln(a + half) - (a + half) * np.log(b + 0.5 * s)
        ).sum()
        return -(ll - 0.5 * ((log_a - la0) / alpha_spread) ** 2)

    res = minimize_scalar(
        negative_log_posterior,
        bounds=(math.log(1e-2), math.log(1e3)),
        method="bounded",
        options={"xatol": 1e-4, "maxiter": max_iter},
    )
    a = math.exp(float(res.x))
    return VariancePrior(a, a * m)


def pooling_weights(distances: np.ndarray, bandwidth: float, cutoff: float = 6.0) -> np.ndarray:
    """`(K, K)` weights `exp(-d / bandwidth)` of :func:`pooled_variances` (1 on the diagonal).

    Weights beyond `cutoff` bandwidths (`exp(-6) = 0.0025` at the default) are
    zero. Each such weight is tiny, but a policy far from all others has many
    far neighbours, and with their scatter summed the far policies' variance
    outweighs its own few returns: on the released cartpole_swingup policies
    the best policy (return sd 0.05, its nearest neighbour 1.5 median distances
    away) got a variance of 2.2 from two returns 0.02 apart and lost to an
    erratic policy. With the cutoff, A-OPS regret at 100 rollouts went from
    0.09 to 0.04 (seeds 805-904, K=50) and from 0.05 to 0.00 (seeds 2000-2059)
    with nothing worse at 25 or 50 (measured with the OPE-noise prior at 0.5 and
    the bandwidth then a fraction of the median distance; with the mean distance
    any cutoff from 4 to 7 bandwidths gives the same regret).
    A cutoff at 3 bandwidths removes the floor of erratic policies whose
    relatives sit 3-4 bandwidths away and tripled the regret at 50; 4 was
    better on some seed sets and worse at K=20.

    Args:
        distances: `(K, K)` policy distances.
        bandwidth: distance scale of the weights.
        cutoff: distance, in bandwidths, beyond which a weight is zero
            (`inf`: none is).
    """
    if not bandwidth > 0:
        raise ArgumentError(f"Expected a positive `bandwidth`, got {bandwidth}.")
    if not cutoff > 0:
        raise ArgumentError(f"Expected a positive `cutoff`, got {cutoff}.")
    d = np.asarray(distances, dtype=np.float64)
    w = np.where(d > cutoff * bandwidth, 0.0, np.exp(-d / bandwidth))
    np.fill_diagonal(w, 1.0)
    return w


def pooled_variances(
    weights: np.ndarray,
    count: np.ndarray,
    m2: np.ndarray,
    *,
    min_dof: float = 1.0,
    floor: float = 1e-6,
    max_inflation: float = 2.0,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """Each policy's return variance pooled over similar policies (``noise="pooled"``).

    `v_k = sum_j w_kj S_j / sum_j w_kj nu_j` with `w_kj = exp(-d_kj / bandwidth)`
    (`w_kk = 1`, zero beyond a cutoff, :func:`pooling_weights`), `S_j` the within-policy sum of
    squared deviations and `nu_j = n_j - 1` its degrees of freedom: a kernel
    (Nadaraya-Watson) estimate of the variance of similar policies' returns. A
    policy's own returns can raise its variance above that of the others around
    it, not lower it: where the others carry at least `min_dof` weighted degrees
    of freedom, `v_k` is at least their pooled variance (the sums without `j = k`).

    Pooling the scatters themselves, not their logarithms or a per-policy
    posterior, keeps the estimate unbiased when returns are heavy-tailed: an
    erratic policy that fails one episode in five usually shows two or three
    steady returns, whose small sample variance a per-policy estimate would
    trust, while the scatter of its similar (equally erratic) policies still
    carries their failures. Policies that really are steady and unlike the
    erratic ones keep their small variance. On the released cartpole_swingup
    policies the floor at the others' variance halved A-OPS regret at 50
    rollouts (0.67 to 0.49) and cut it from 0.17 to 0.03 at 100.

    The estimate rests on `nu = sum_j w_kj nu_j` weighted degrees of freedom,
    often only a few. Treating it as the scale of a scaled-inverse-chi^2
    posterior, the returns' marginal is a Student-t whose variance is
    `v_k nu / (nu - 2)`: that moment-matched variance is returned, the factor
    capped at `max_inflation` (which it reaches for `nu <= 4` at the default 2;
    1 turns it off). The same rule as the heteroscedastic model's; it keeps
    estimates from three or four returns from being taken at face value. On
    the released policies (K=50) it lowered the regret at 25 rollouts on every
    seed set measured (1.13 to 1.08 on seeds 805-904, 1.32 to 1.14 on
    4000-4059) and at 50 on seeds 805-904 (0.49 to 0.27), for 0.03 to 0.09
    at 100 there.

    Args:
        weights: `(K, K)` weights from :func:`pooling_weights` (the GP uses a
            bandwidth of a fraction of the mean policy distance).
        count: `(K,)` returns per policy.
        m2: `(K,)` within-policy sums of squared deviations.
        min_dof: the weighted degrees of freedom a policy needs; below it its
            entry is nan (the caller then uses the shared return noise).
        floor: the smallest variance returned (identical returns give 0).
        max_inflation: largest Student-t factor `nu / (nu - 2)` applied.
        rows: the policies whose variance is wanted (default all; the others
            are nan). The cost is `O(len(rows) * P)` for `P` policies with
            scatter, not `O(K^2)`.

    Returns:
        `(K,)` variances, nan where there is too little nearby scatter.

    Examples:
        >>> import numpy as np
        >>> d = np.array([[0.0, 0.1, 5.0], [0.1, 0.0, 5.0], [5.0, 5.0, 0.0]])
        >>> w = pooling_weights(d, bandwidth=0.2)
        >>> v = pooled_variances(w, np.array([3, 3, 1]), np.array([0.0, 8.0, 0.0]))
        >>> np.round(v, 3)  # policy 0's steady returns do not make it steadier than policy 1
        array([8.  , 4.98,  nan])
        >>> np.round(pooled_variances(w, np.array([3, 3, 1]), np.array([0.0, 8.0, 0.0]),
        ...                           max_inflation=1.0), 3)  # the plug-in estimates
        array([4.  , 2.49,  nan])
    """
    if not max_inflation >= 1.0:
        raise ArgumentError(f"Expected `max_inflation` >= 1, got {max_inflation}.")
    dof = np.maximum(np.asarray(count, dtype=np.float64) - 1.0, 0.0)
    s = np.maximum(np.asarray(m2, dtype=np.float64), 0.0)
    k = dof.shape[0]
    rows = np.arange(k) if rows is None else np.asarray(rows, dtype=np.int64)
    scatter = np.flatnonzero((dof > 0) | (s > 0))  # the only policies that contribute
    w = weights[np.ix_(rows, scatter)]
    den, num = w @ dof[scatter], w @ s[scatter]
    # The same without each policy's own returns (w_kk = 1 on the diagonal).
    den_others, num_others = den - dof[rows], num - s[rows]
    v = num / np.maximum(den, 1e-300)
    others = num_others / np.maximum(den_others, 1e-300)
    v = np.where(den_others >= min_dof, np.maximum(v, others), v)
    inflation = np.where(den > 2.0, den / np.maximum(den - 2.0, 1e-300), np.inf)
    v = v * np.minimum(inflation, max_inflation)
    out = np.full(k, np.nan)
    out[rows] = np.where(den >= min_dof, np.maximum(v, floor), np.nan)
    return out
