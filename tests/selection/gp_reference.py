"""An independent reference of `PolicyGP`'s mathematics: the oracle of the GP tests.

The package computes the posterior and the MAP objective from one Gaussian
pseudo-observation per policy (`torchrl_aops/selection/models/_gp_objective.py`).
This module computes the same quantities the slow, obvious way, in torch: a
dense GP over every single observation (each OPE value and each return its own
row, `torch.distributions.MultivariateNormal`), the hyper-parameter priors with
`torch.distributions.InverseGamma` / `Normal`, and the noise variances written
out again from their definitions. Only the prior covariance matrix comes from
the model's GPyTorch kernel (`PolicyGP.covariance`), so a custom kernel is
checked against its own covariance.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import InverseGamma, MultivariateNormal, Normal

from torchrl_aops.selection.models.gp import PolicyGP
from torchrl_aops.selection.models.noise import pooled_variances, pooling_weights
from torchrl_aops.selection.observations import PolicyObservations


def _off_diagonal(d: torch.Tensor) -> torch.Tensor:
    iu = torch.triu_indices(d.shape[0], d.shape[0], 1)
    off = d[iu[0], iu[1]]
    return off[off > 0]


def noise_variances(gp: PolicyGP, obs: PolicyObservations) -> tuple[torch.Tensor, torch.Tensor]:
    """`(M, K)` OPE and `(K,)` return noise variances in standardised units."""
    _, scale = gp.units(obs)
    m, k = obs.ope.shape
    with torch.no_grad():
        s2r = gp.return_noise.detach().reshape(())
        rho = s2r.expand(m) if gp.tie_noise else gp.ope_noise.detach()[:m]
        ope_var = rho.unsqueeze(-1).expand(m, k)
        if obs.ope_stderr is not None:
            known = (obs.ope_stderr / scale).square().nan_to_num(0.0)
            ope_var = known + (ope_var if gp.learn_ope_noise else 1e-6)
        if gp.noise == "pooled":
            d = gp.distances
            bandwidth = gp.variance_bandwidth * float(_off_diagonal(d).mean())
            w = pooling_weights(d.numpy(), bandwidth)
            pooled = torch.from_numpy(
                pooled_variances(w, obs.count.numpy(), (obs.m2 / scale**2).numpy())
            )
            ret_var = torch.where(pooled.isnan(), s2r, pooled)
        elif gp.noise == "heteroscedastic":
            a = gp.variance_alpha.detach()
            dof = (obs.count - 1.0).clamp_min(0.0)
            # The Student-t marginal's variance: (beta + S/2) / max(alpha + nu/2 - 1, alpha).
            ret_var = (a * s2r + 0.5 * obs.m2 / scale**2) / torch.maximum(a + 0.5 * dof - 1.0, a)
        else:
            ret_var = s2r.expand(k)
    return ope_var.clone(), ret_var.clone()


def dense(gp: PolicyGP, obs: PolicyObservations, returns):
    """Posterior mean `(K,)`, covariance `(K, K)` (raw units) and log marginal likelihood.

    Args:
        gp: the model (its current hyper-parameters).
        obs: the observations (OPE values and the statistics of `returns`).
        returns: every `(policy, return)` in `obs`, one row of the dense GP each.

    The units are the model's (its last fit's standardisation, else `obs`'s own).
    """
    centre, scale = gp.units(obs)
    ope_var, ret_var = noise_variances(gp, obs)
    ope = obs.ope
    idx, val, var, src = [], [], [], []
    for m in range(ope.shape[0]):
        for k in range(ope.shape[1]):
            if not math.isnan(float(ope[m, k])):
                idx.append(k)
                val.append((float(ope[m, k]) - centre) / scale)
                var.append(float(ope_var[m, k]))
                src.append(m)
    for k, v in returns:
        idx.append(k)
        val.append((v - centre) / scale)
        var.append(float(ret_var[k]))
        src.append(-1)
    kf = gp.covariance()  # the kernel, the bias and the nugget
    m0 = float(gp.mean_module.constant.detach())
    if not idx:
        return centre + scale * torch.full((kf.shape[0],), m0, dtype=torch.float64), kf, 0.0
    idx = torch.tensor(idx)
    val = torch.tensor(val, dtype=torch.float64)
    c = kf[idx][:, idx] + torch.diag(torch.tensor(var, dtype=torch.float64))
    if gp.priors.ope_bias is not None:  # each source's errors: a GP of r_s times the kernel
        h = gp.hyperparameters()
        kern = kf - h["bias"] - h["nugget"] * torch.eye(kf.shape[0], dtype=kf.dtype)
        s = torch.tensor(src)
        same = (s[:, None] == s[None, :]) & (s[:, None] >= 0)
        share = torch.tensor(h["ope_bias"], dtype=kf.dtype)[s.clamp_min(0)]
        c = c + torch.where(same, share[:, None] * kern[idx][:, idx], 0.0)
    lml = MultivariateNormal(torch.full_like(val, m0), c).log_prob(val)
    ks = kf[:, idx]
    mean = m0 + ks @ torch.linalg.solve(c, val - m0)
    cov = kf - ks @ torch.linalg.solve(c, ks.T)
    return centre + scale * mean, scale**2 * cov, float(lml)


def _inverse_gamma(x, mode: float, alpha: float) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=torch.float64)
    a = torch.tensor(alpha, dtype=torch.float64)
    return InverseGamma(a, torch.tensor(mode * (alpha + 1.0), dtype=torch.float64)).log_prob(x)


def log_prior(gp: PolicyGP, obs: PolicyObservations) -> float:
    """The hyper-parameters' log prior as the MAP objective counts it."""
    p = gp.priors
    with torch.no_grad():
        h = gp.hyperparameters()
        f64 = torch.float64
        total = Normal(torch.tensor(0.0, dtype=f64), torch.tensor(p.mean_std, dtype=f64)).log_prob(
            torch.tensor(h["mean"], dtype=f64)
        )
        total = total + _inverse_gamma(h["bias"], *p.bias)
        if p.nugget is not None:  # each policy's own part of its value, `tau^2 I`
            total = total + _inverse_gamma(h["nugget"], *p.nugget)
        if gp.is_custom_kernel:
            for _, module, prior, closure, _ in gp.kernel.named_priors():
                total = total + prior.log_prob(closure(module)).sum()
        else:
            ls = gp.distance_kernel.lengthscale_prior  # re-centred on the median distance
            total = total + _inverse_gamma(h["outputscale"], *p.outputscale)
            total = total + InverseGamma(ls.concentration.double(), ls.rate.double()).log_prob(
                torch.tensor(h["lengthscale"], dtype=torch.float64)
            )
        m = obs.num_sources
        if m and p.ope_bias is not None:
            total = total + _inverse_gamma(torch.tensor(h["ope_bias"][:m]), *p.ope_bias).sum()
        if m and not gp.tie_noise and (obs.ope_stderr is None or gp.learn_ope_noise):
            total = total + _inverse_gamma(torch.tensor(h["ope_noise"][:m]), *p.ope_noise).sum()
        if obs.num_returns or (gp.tie_noise and m):
            total = total + _inverse_gamma(h["return_noise"], *p.return_noise)
        if gp.noise == "heteroscedastic" and obs.num_returns:
            a = gp.variance_alpha.detach()
            _, ret_var = noise_variances(gp, obs)
            per_policy = InverseGamma(a, a * h["return_noise"]).log_prob(ret_var)
            total = total + per_policy[obs.count > 0].sum()
    return float(total)


def log_posterior(gp: PolicyGP, obs: PolicyObservations, returns) -> float:
    """Dense log marginal likelihood plus log prior: the MAP objective, computed slowly."""
    return dense(gp, obs, returns)[2] + log_prior(gp, obs)
