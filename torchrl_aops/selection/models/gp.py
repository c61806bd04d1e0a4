"""The A-OPS Gaussian process over a finite set of policies.

Latent values `mu ~ GP(m, k)` over the K policies with `k` a kernel of the
policy-distance matrix (:mod:`torchrl_aops.selection.models.kernels`). Observations are OPE
estimates `rho_mk ~ N(mu_k, sigma_rho_m^2 [+ stderr_mk^2])` and episodic returns
`r_k^i ~ N(mu_k, sigma_r^2)` (the paper), `N(mu_k, v_k)` with `v_k` the
within-policy scatter pooled over similar policies (``noise="pooled"``), or
`N(mu_k, v_k)` with a per-policy variance shrunk towards `sigma_r^2`
(``noise="heteroscedastic"``).

All observations of one policy combine into one Gaussian "pseudo-observation"
`y_k` of precision `lambda_k` (the paper's equation), so the posterior and the
log marginal likelihood cost O(K^3) whatever the number of rollouts. With
`B = I + Λ^½ K Λ^½` (well conditioned even where `lambda_k = 0`):

    mean = m + K Λ^½ B⁻¹ Λ^½ (y - m)
    cov  = K - K Λ^½ B⁻¹ Λ^½ K
    log p(all obs) = -½ aᵀB⁻¹a - ½ log|B| - N/2 log 2π - ½ Σ_j log v_j - ½ Σ_k Q_k

with `a = Λ^½ (y - m)` and `Q_k` the within-policy scatter of the observations
around `y_k` (the terms that identify the return noise).

The model works in standardised units (observations centred and scaled by
:meth:`PolicyObservations.location_scale`), so the default priors suit returns
of any magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.means import ConstantMean
from gpytorch.priors import NormalPrior
from scipy.optimize import minimize

from ..observations import PolicyObservations
from ..posterior import PolicyPosterior
from ._gp_objective import ObjectiveData, evaluate, unpack
from ._gp_objective import posterior as _posterior
from .kernels import KernelName, PolicyDistanceKernel, policy_kernel
from .noise import fit_variance_prior, pooled_variances, pooling_weights
from .priors import InverseGammaPrior
from .trust import OPETrust

__all__ = ["GPPriors", "PolicyGP"]

NoiseModel = Literal["heteroscedastic", "homoscedastic", "pooled"]
MeanModel = Literal["pessimistic", "constant"]
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GPPriors:
    """Inverse-gamma priors of the hyper-parameters, in standardised units.

    Each variance prior is given by its mode and shape (`alpha`); the
    length-scale prior's mode is `lengthscale_mode` times the median distance.
    The defaults were chosen by measuring selection regret on the released
    cartpole_swingup policies (see `benchmarks/paper_cartpole.py`).

    Attributes:
        outputscale: (mode, alpha) of the kernel variance `sigma_k^2`.
        bias: (mode, alpha) of the constant (bias) kernel variance.
        lengthscale: (mode relative to the median distance, alpha).
        ope_noise: (mode, alpha) of each OPE source's noise variance. Mode 1
            (in units of the spread of the observed values): on the released
            cartpole_swingup policies FQE's squared error is 0.35 of the OPE
            variance over all 76 but 0.66 over its top 10, where the choice is
            made (FQE overestimates the policies it ranks highest); mode 0.5,
            fitted to about 0.3, gave 3.21 / 3.10 regret at 1 / 5 rollouts
            against 2.78 / 2.83 (seeds 805-904, K=50).
        return_noise: (mode, alpha) of the return noise variance `sigma_r^2`.
        mean_std: standard deviation of the Normal prior on the constant mean.
        variance_alpha: (mode, log-space spread) of the hyper-prior on the
            shape of the per-policy return-variance prior (heteroscedastic
            noise, see :mod:`torchrl_aops.selection.models.noise`).
    """

    outputscale: tuple[float, float] = (0.5, 2.0)
    bias: tuple[float, float] = (0.1, 2.0)
    lengthscale: tuple[float, float] = (1.0, 2.0)
    ope_noise: tuple[float, float] = (1.0, 5.0)
    return_noise: tuple[float, float] = (0.1, 0.5)
    mean_std: float = 1.0
    variance_alpha: tuple[float, float] = (1.0, 1.0)


# Pooling distance of noise="pooled", as a fraction of the mean policy distance.
DEFAULT_VARIANCE_BANDWIDTH = 0.2


def _off_diagonal(d: torch.Tensor) -> torch.Tensor:
    """The positive distances between distinct policies (upper triangle)."""
    k = d.shape[0]
    iu = torch.triu_indices(k, k, 1)
    off = d[iu[0], iu[1]]
    return off[off > 0]


def _median_distance(d: torch.Tensor) -> float:
    off = _off_diagonal(d)
    return float(off.median()) if off.numel() else 1.0


def _mean_distance(d: torch.Tensor) -> float:
    off = _off_diagonal(d)
    return float(off.double().mean()) if off.numel() else 1.0


class PolicyGP(gpytorch.Module):
    """Gaussian process over K policies with OPE and return observations.

    Args:
        distances: `(K, K)` policy-distance matrix.
        kernel: `"matern12+52"` (default: `0.2 * Matérn 1/2 + 0.8 * Matérn 5/2`),
            `"matern12"` (the paper), `"matern32"`, `"matern52"` or `"rbf"`.
        num_ope_sources: number `M` of OPE sources (rows of the OPE array).
        noise: `"pooled"` (default, as in :class:`ActivePolicySelector`: each
            policy's return variance is the scatter of its own and similar
            policies' returns, :func:`torchrl_aops.selection.models.noise.pooled_variances`;
            `sigma_r^2` where there is no nearby scatter yet),
            `"heteroscedastic"` (each policy's return variance estimated and
            shrunk towards a shared `sigma_r^2`) or `"homoscedastic"` (the
            paper: one `sigma_r^2`).
        variance_bandwidth: with `noise="pooled"`, the distance scale of the
            pooling weights as a fraction of the mean policy distance (not the
            median: policies come in families, and the median of a clustered
            set of distances jumps between the within- and between-family
            distances from one candidate set to the next).
        tie_noise: share one noise variance between OPE and returns (the
            authors' released code); implies homoscedastic noise.
        learn_ope_noise: with known OPE standard errors, also learn an excess
            OPE noise variance added to them (default True); False trusts them.
        priors: hyper-parameter priors, see :class:`GPPriors`.
        mean: `"pessimistic"` (default): the prior mean is held at the lowest
            value observed (OPE or mean return), so a policy is believed good
            only as far as its own and similar policies' evidence says so, and
            an isolated high OPE estimate is discounted; `"constant"`: a
            constant mean fitted by MAP (the paper).
        jitter: relative diagonal jitter tried first when a Cholesky fails.
        trust: per-policy OPE-noise multipliers fitted with the other
            hyper-parameters (:class:`~torchrl_aops.selection.models.trust.OPETrust`:
            noise growing with a support feature, and/or heavy-tailed); None
            (default): one OPE noise per source (the paper).

    Examples:
        >>> import torch
        >>> from torchrl_aops.selection.observations import PolicyObservations
        >>> d = torch.tensor([[0.0, 0.1, 1.0], [0.1, 0.0, 1.0], [1.0, 1.0, 0.0]])
        >>> ope = torch.tensor([[1.0, 2.0, 0.0]], dtype=torch.float64)
        >>> obs = PolicyObservations.empty(3, ope=ope)
        >>> gp = PolicyGP(d, num_ope_sources=1)
        >>> _ = gp.fit(obs)
        >>> gp.posterior(obs).mean.shape
        torch.Size([3])
    """

    def __init__(
        self,
        distances,
        *,
        kernel: KernelName = "matern12+52",
        num_ope_sources: int = 0,
        noise: NoiseModel = "pooled",
        tie_noise: bool = False,
        learn_ope_noise: bool = True,
        priors: GPPriors | None = None,
        mean: MeanModel = "pessimistic",
        jitter: float = 1e-8,
        variance_bandwidth: float = DEFAULT_VARIANCE_BANDWIDTH,
        trust: OPETrust | None = None,
    ):
        super().__init__()
        if trust is not None and not isinstance(trust, OPETrust):
            raise TypeError(
                f"Expected `trust` to be an OPETrust or None, got {type(trust).__name__}."
            )
        self.trust = trust
        if mean not in ("pessimistic", "constant"):
            raise ValueError(f"Expected `mean` in ('pessimistic', 'constant'), got {mean!r}.")
        self.mean_kind = mean
        if noise not in ("heteroscedastic", "homoscedastic", "pooled"):
            raise ValueError(
                "Expected `noise` in ('heteroscedastic', 'homoscedastic', 'pooled'), "
                f"got {noise!r}."
            )
        if isinstance(variance_bandwidth, bool) or not float(variance_bandwidth) > 0:
            raise ValueError(
                f"Expected a positive `variance_bandwidth`, got {variance_bandwidth!r}."
            )
        self.variance_bandwidth = float(variance_bandwidth)
        self.priors = priors if priors is not None else GPPriors()
        self.noise = "homoscedastic" if tie_noise else noise
        self.tie_noise = bool(tie_noise)
        self.learn_ope_noise = bool(learn_ope_noise)
        self.num_ope_sources = int(num_ope_sources)
        self.jitter = float(jitter)
        p = self.priors
        with torch.no_grad():
            base = PolicyDistanceKernel(distances, kernel)
        self.covar_module = policy_kernel(
            base.distances,
            kernel,
            # re-centred on the median distance by set_distances below
            lengthscale_prior=InverseGammaPrior.from_mode(*p.lengthscale),
            outputscale_prior=InverseGammaPrior.from_mode(*p.outputscale),
            bias_prior=InverseGammaPrior.from_mode(*p.bias),
        )
        self.mean_module = ConstantMean(constant_prior=NormalPrior(0.0, p.mean_std))
        m = max(self.num_ope_sources, 1)
        self.register_parameter("raw_ope_noise", torch.nn.Parameter(torch.zeros(m)))
        self.register_constraint("raw_ope_noise", GreaterThan(1e-6))
        self.register_parameter("raw_return_noise", torch.nn.Parameter(torch.zeros(1)))
        self.register_constraint("raw_return_noise", GreaterThan(1e-6))
        if not self.tie_noise:
            self.register_prior(
                "ope_noise_prior",
                InverseGammaPrior.from_mode(*p.ope_noise),
                lambda mod: mod.ope_noise,
            )
        self.register_prior(
            "return_noise_prior",
            InverseGammaPrior.from_mode(*p.return_noise),
            lambda mod: mod.return_noise,
        )
        # Shape alpha of the per-policy return-variance prior (heteroscedastic noise).
        self.register_buffer("variance_alpha", torch.tensor(float(self.priors.variance_alpha[0])))
        self._prior_cache = None
        self._pool_weights = None  # (K, K) weights of noise="pooled", built on first use
        # Trust parameters (models/trust.py), log values; empty without trust.
        self.register_buffer("trust_theta", torch.zeros(0, dtype=torch.float64))
        self.to(torch.float64)
        # The kernel was built at the default dtype: set the distances at full precision, which
        # also caches their median (length-scale) and mean (pooling distance) and re-centres
        # the length-scale prior (set_distances and load_state_dict renew them the same way).
        self.set_distances(distances)
        self.reset_hyperparameters()
        if self.trust is not None:
            self.trust_theta = torch.from_numpy(self.trust.initial(self.num_policies))

    # ------------------------------------------------------------------ parameters
    @property
    def distance_kernel(self) -> PolicyDistanceKernel:
        return self.covar_module.kernels[0].base_kernel

    @property
    def num_policies(self) -> int:
        return self.distance_kernel.num_policies

    @property
    def ope_noise(self) -> torch.Tensor:
        if self.tie_noise:
            return self.return_noise.expand(max(self.num_ope_sources, 1))
        return self.raw_ope_noise_constraint.transform(self.raw_ope_noise)

    @property
    def return_noise(self) -> torch.Tensor:
        return self.raw_return_noise_constraint.transform(self.raw_return_noise)

    def _set(self, name: str, value: float | torch.Tensor, module=None) -> None:
        """Set the constrained value of raw parameter `name` of `module` (default: the GP)."""
        module = self if module is None else module
        constraint = getattr(module, f"{name}_constraint")
        raw = getattr(module, name)
        v = torch.as_tensor(value, dtype=raw.dtype).expand_as(raw)
        with torch.no_grad():
            raw.copy_(constraint.inverse_transform(v))

    def reset_hyperparameters(self, scale: float = 1.0) -> None:
        """The paper's initial values: length-scale = median distance, noise 1000, offset 0.

        `scale` converts the raw-unit noise of 1000 to standardised units.
        """
        median = self._median
        noise = min(max(1000.0 / scale**2, 1e-3), 1e3)
        with torch.no_grad():
            self.distance_kernel.lengthscale = median
            self.covar_module.kernels[0].outputscale = 1.0
            self.covar_module.kernels[1].constant = torch.tensor(
                10.0 / scale**2, dtype=torch.float64
            )
            self.mean_module.constant.zero_()
        self._set("raw_ope_noise", noise)
        self._set("raw_return_noise", noise)

    def hyperparameters(self) -> dict[str, float | list[float]]:
        """Current hyper-parameters in standardised units (for logs and reports)."""
        with torch.no_grad():
            return {
                "mean": float(self.mean_module.constant),
                "outputscale": float(self.covar_module.kernels[0].outputscale),
                "lengthscale": float(self.distance_kernel.lengthscale),
                "bias": float(self.covar_module.kernels[1].constant),
                "ope_noise": self.ope_noise.tolist(),
                "return_noise": float(self.return_noise),
                "variance_alpha": float(self.variance_alpha),
                "ope_noise_multipliers": self.trust_multipliers().tolist(),
            }

    # ------------------------------------------------------------------ trust (models/trust.py)
    def _trust_block(self) -> np.ndarray:
        """The trust parameters for the current number of policies."""
        return self.trust.resize(self.trust_theta.numpy(), self.num_policies)

    def _uses_trust(self, obs: PolicyObservations | None) -> bool:
        m = self.num_ope_sources if obs is None else obs.num_sources
        return self.trust is not None and m > 0

    def trust_multipliers(self) -> torch.Tensor:
        """`(K,)` current multipliers of each policy's OPE noise (ones without `trust`)."""
        if self.trust is None:
            return torch.ones(self.num_policies, dtype=torch.float64)
        return torch.from_numpy(self.trust.multipliers(self._trust_block(), self.num_policies))

    def set_distances(self, distances) -> None:
        """Swap in a new `(K', K')` distance matrix and re-centre the length-scale prior."""
        self.distance_kernel.set_distances(distances)
        self._distances_changed()

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Load parameters and buffers, the distances too, and renew what derives from them."""
        state_dict = dict(state_dict)
        # The trust block's length follows K and the trust kind; states saved before it existed
        # have none (the current one is kept).
        trust_theta = state_dict.pop("trust_theta", None)
        state_dict["trust_theta"] = self.trust_theta
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        if trust_theta is not None:
            self.trust_theta = trust_theta.detach().clone().to(torch.float64)
        self._distances_changed()
        return out

    def _distances_changed(self) -> None:
        """Re-centre the length-scale prior and drop the caches built from the distances."""
        k = self.distance_kernel
        median = self._median = _median_distance(k.distances)
        self._mean_distance = _mean_distance(k.distances)
        p = self.priors
        prior = InverseGammaPrior.from_mode(p.lengthscale[0] * median, p.lengthscale[1])
        # Registered again, not just assigned: GPyTorch's `named_priors` (and so `log_prior`)
        # reads the registry, which a plain attribute assignment leaves holding the old prior.
        k.register_prior(
            "lengthscale_prior",
            prior.to(torch.float64),
            k._lengthscale_param,
            k._lengthscale_closure,
        )
        self._prior_cache = None
        self._pool_weights = None

    # ------------------------------------------------------------------ the math
    def covariance(self) -> torch.Tensor:
        """Prior covariance `(K, K)` in standardised units."""
        k = self.num_policies
        x = torch.arange(k, dtype=torch.float64).unsqueeze(-1)
        ker = self.covar_module.kernels[0]
        cov = ker.outputscale * ker.base_kernel.forward(x, x)
        return cov + self.covar_module.kernels[1].constant

    def noise_variances(self, obs: PolicyObservations) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation noise variances in standardised units.

        Returns:
            `(M, K)` OPE noise variances and `(K,)` per-policy return variances.
        """
        _, scale = obs.location_scale()
        return self._noise_variances(obs, scale)

    def _noise_variances(self, obs: PolicyObservations, scale: float):
        m, k = obs.ope.shape
        ope_var = self.ope_noise[:m].unsqueeze(-1).expand(m, k)
        if self._uses_trust(obs):
            theta = torch.from_numpy(self._trust_block())
            ope_var = ope_var * self.trust.multipliers_torch(theta, k)
        if obs.ope_stderr is not None:
            known = (obs.ope_stderr / scale).square().nan_to_num(0.0)
            ope_var = known + (ope_var if self.learn_ope_noise else 1e-6)
        if self.noise == "pooled":
            pooled = torch.from_numpy(self._pooled(obs, scale))
            ret_var = torch.where(pooled.isnan(), self.return_noise, pooled)
        elif self.noise == "heteroscedastic":
            a = self.variance_alpha
            dof = (obs.count - 1.0).clamp_min(0.0)
            # Variance of the Student-t marginal of the returns (moment matched), not the
            # plug-in 1/E[1/v]: a few lucky returns of an erratic policy stay uncertain.
            ret_var = (a * self.return_noise + 0.5 * obs.m2 / scale**2) / torch.maximum(
                a + 0.5 * dof - 1.0, a
            )
        else:
            ret_var = self.return_noise.expand(k)
        return ope_var, ret_var

    def _pooled(self, obs: PolicyObservations, scale: float) -> np.ndarray:
        """Pooled return variances in standardised units (nan: the shared sigma_r^2)."""
        if self._pool_weights is None:
            d = self.distance_kernel.distances
            bandwidth = self.variance_bandwidth * self._mean_distance
            self._pool_weights = pooling_weights(d.numpy(), bandwidth)
        return pooled_variances(self._pool_weights, obs.count.numpy(), (obs.m2 / scale**2).numpy())

    def fit_noise(self, obs: PolicyObservations) -> None:
        """Empirical-Bayes fit of how much return noise differs between policies."""
        if self.noise != "heteroscedastic" or not bool((obs.count > 1).any()):
            return
        _, scale = obs.location_scale()
        mode, spread = self.priors.variance_alpha
        vp = fit_variance_prior(
            obs.count,
            obs.m2 / scale**2,
            float(self.return_noise.detach()),
            alpha_mode=mode,
            alpha_spread=spread,
            init=float(self.variance_alpha),
        )
        self.variance_alpha.fill_(vp.alpha)

    def _terms(self, obs: PolicyObservations):
        centre, scale = obs.location_scale()
        ope = (obs.ope - centre) / scale
        have = ~torch.isnan(ope)
        ope0 = ope.nan_to_num(0.0)
        ope_var, ret_var = self._noise_variances(obs, scale)
        n = obs.count
        rbar = (obs.mean - centre) / scale
        m2 = obs.m2 / scale**2
        prec_ope = have / ope_var
        prec = prec_ope.sum(0) + n / ret_var
        wsum = (prec_ope * ope0).sum(0) + n * rbar / ret_var
        seen = prec > 0
        y = torch.where(seen, wsum / prec.clamp_min(1e-300), torch.zeros_like(prec))
        # Within-policy scatter around y_k and the log-variance terms.
        q = (prec_ope * (ope0 - y).square()).sum(0) + (m2 + n * (rbar - y).square()) / ret_var
        num_obs = have.sum() + n.sum()
        logv = (have * ope_var.log()).sum() + (n * ret_var.log()).sum()
        return centre, scale, prec, y, q, num_obs, logv, ret_var

    def _cholesky_b(self, kmat: torch.Tensor, sq: torch.Tensor):
        k = kmat.shape[0]
        eye = torch.eye(k, dtype=kmat.dtype)
        jit = 0.0
        diag_scale = float(kmat.diagonal().mean().detach().clamp_min(1e-12))
        for attempt in range(6):
            kj = kmat + jit * diag_scale * eye if jit else kmat
            b = eye + sq.unsqueeze(-1) * kj * sq.unsqueeze(-2)
            chol, info = torch.linalg.cholesky_ex(b)
            if int(info) == 0:
                return chol, kj
            jit = self.jitter * 100.0**attempt
        raise torch.linalg.LinAlgError(
            "Cholesky of the GP system failed even with jitter; the distance matrix may be "
            "far from a valid metric for this kernel (try kernel='matern12')."
        )

    def log_marginal_likelihood(self, obs: PolicyObservations) -> torch.Tensor:
        """Log density of every observation (OPE values and returns), in standardised units."""
        _, _, prec, y, q, num_obs, logv, _ = self._terms(obs)
        kmat = self.covariance()
        sq = prec.sqrt()
        chol, _ = self._cholesky_b(kmat, sq)
        a = sq * (y - self.mean_module.constant)
        c = torch.cholesky_solve(a.unsqueeze(-1), chol).squeeze(-1)
        return (
            -0.5 * (a * c).sum()
            - chol.diagonal().log().sum()
            - 0.5 * num_obs * _LOG_2PI
            - 0.5 * logv
            - 0.5 * q.sum()
        )

    def log_prior(self, obs: PolicyObservations | None = None) -> torch.Tensor:
        """Sum of the hyper-parameter log priors (and of the per-policy noise priors)."""
        if self._prior_cache is None:
            self._prior_cache = [(m, p, c) for _, m, p, c, _ in self.named_priors()]
        total = torch.zeros((), dtype=torch.float64)
        for module, prior, closure in self._prior_cache:
            value = closure(module)
            if prior is getattr(self, "ope_noise_prior", None):
                value = value[: obs.num_sources] if obs is not None else value
            total = total + prior.log_prob(value).sum()
        if obs is not None and self.noise == "heteroscedastic" and obs.num_returns:
            # The per-policy variances' own prior, IG(alpha, alpha * sigma_r^2).
            _, scale = obs.location_scale()
            _, ret_var = self._noise_variances(obs, scale)
            a = self.variance_alpha
            b = a * self.return_noise
            lp = a * b.log() - torch.lgamma(a) - (a + 1.0) * ret_var.log() - b / ret_var
            total = total + (lp * (obs.count > 0)).sum()
        if self._uses_trust(obs):
            total = total + self.trust.log_prior_torch(torch.from_numpy(self._trust_block()))
        return total

    def log_posterior(self, obs: PolicyObservations) -> torch.Tensor:
        """Unnormalised log posterior of the hyper-parameters (the MAP objective)."""
        return self.log_marginal_likelihood(obs) + self.log_prior(obs)

    def posterior(self, obs: PolicyObservations) -> PolicyPosterior:
        """Posterior over the K policy values, in the observations' units."""
        centre, scale = obs.location_scale()
        data, _ = self._objective_data(obs)
        theta, fixed = self._theta(data)
        mean, var, cov_fn = _posterior(theta, data, fixed, self.jitter)

        def covariance() -> torch.Tensor:
            return torch.from_numpy(cov_fn()) * scale**2

        return PolicyPosterior(
            centre + scale * torch.from_numpy(mean),
            variance=scale**2 * torch.from_numpy(var),
            covariance_fn=covariance,
        )

    # ------------------------------------------------------------------ fitting
    def _objective_data(self, obs: PolicyObservations) -> tuple[ObjectiveData, float]:
        centre, scale = obs.location_scale()
        ope = ((obs.ope - centre) / scale).numpy()
        mask = (~np.isnan(ope)).astype(np.float64)
        known = np.zeros_like(ope)
        if obs.ope_stderr is not None:
            known = np.nan_to_num((obs.ope_stderr.numpy() / scale) ** 2)
        p = self.priors
        kern = self.distance_kernel
        lprior = kern.lengthscale_prior
        m = obs.num_sources
        fit_ope = m > 0 and not self.tie_noise and (obs.ope_stderr is None or self.learn_ope_noise)
        fit_ret = self.tie_noise and m > 0 or obs.num_returns > 0
        data = ObjectiveData(
            distances=kern.distances.numpy(),
            components=kern.components,
            ope=np.nan_to_num(ope),
            mask=mask,
            known_var=known,
            count=obs.count.numpy(),
            rbar=((obs.mean - centre) / scale).numpy(),
            m2=(obs.m2 / scale**2).numpy(),
            hetero_alpha=float(self.variance_alpha) if self.noise == "heteroscedastic" else None,
            tie=self.tie_noise,
            learn_ope=self.learn_ope_noise or obs.ope_stderr is None,
            fit_ope=fit_ope,
            fit_ret=fit_ret,
            p_out=(p.outputscale[1], p.outputscale[0] * (p.outputscale[1] + 1.0)),
            p_len=(float(lprior.concentration), float(lprior.rate)),
            p_bias=(p.bias[1], p.bias[0] * (p.bias[1] + 1.0)),
            p_ope=(p.ope_noise[1], p.ope_noise[0] * (p.ope_noise[1] + 1.0)),
            p_ret=(p.return_noise[1], p.return_noise[0] * (p.return_noise[1] + 1.0)),
            mean_std=p.mean_std,
            pooled_var=self._pooled(obs, scale) if self.noise == "pooled" else None,
            trust=self.trust if self._uses_trust(obs) else None,
        )
        return data, self._median

    def _theta(self, data: ObjectiveData) -> tuple[np.ndarray, dict]:
        h = self.hyperparameters()
        theta = [
            h["mean"],
            math.log(h["outputscale"]),
            math.log(h["lengthscale"]),
            math.log(h["bias"]),
        ]
        m = data.ope.shape[0]
        if data.fit_ope:
            theta.extend(np.log(np.asarray(h["ope_noise"][:m])).tolist())
        if data.fit_ret:
            theta.append(math.log(h["return_noise"]))
        if data.trust is not None:
            theta.extend(self._trust_block().tolist())
        fixed = {"ope_noise": np.asarray(h["ope_noise"][:m]), "return_noise": h["return_noise"]}
        return np.asarray(theta, dtype=np.float64), fixed

    def _write_theta(self, theta: np.ndarray, data: ObjectiveData, fixed: dict) -> None:
        p = unpack(theta, data, fixed)
        scale_kernel, bias_kernel = self.covar_module.kernels
        with torch.no_grad():
            self.mean_module.constant.fill_(float(p["mean"]))
        self._set("raw_outputscale", p["outputscale"], scale_kernel)
        self._set("raw_lengthscale", p["lengthscale"], self.distance_kernel)
        self._set("raw_constant", p["bias"], bias_kernel)
        if data.fit_ope:
            rho = torch.as_tensor(np.asarray(p["ope_noise"]), dtype=torch.float64)
            full = self.ope_noise.detach().clone()
            full[: rho.numel()] = rho
            self._set("raw_ope_noise", full)
        if data.fit_ret:
            self._set("raw_return_noise", float(p["return_noise"]))
        if data.trust is not None:
            self.trust_theta = torch.as_tensor(np.asarray(p["trust"]), dtype=torch.float64).clone()

    @staticmethod
    def pessimistic_mean(obs: PolicyObservations) -> float:
        """The lowest observed value (OPE or per-policy mean return), standardised."""
        centre, scale = obs.location_scale()
        vals = torch.cat([obs.ope[~torch.isnan(obs.ope)], obs.mean[obs.count > 0]])
        if vals.numel() == 0:
            return 0.0
        return (float(vals.min()) - centre) / scale

    def fit(
        self,
        obs: PolicyObservations,
        *,
        max_iter: int = 100,
        tolerance: float = 1e-6,
        ftol: float = 1e-6,
    ) -> float:
        """MAP fit of the hyper-parameters (L-BFGS-B), warm-started from their current values.

        The return-noise spread across policies (heteroscedastic noise) is
        fitted first by empirical Bayes, then the kernel, mean and noise
        hyper-parameters by maximising the log posterior.

        Args:
            obs: everything observed.
            max_iter: L-BFGS-B iterations at most.
            tolerance: projected-gradient tolerance (`gtol`).
            ftol: relative change of the log posterior at which the search stops.
                At 1e-6 (about 1e-4 on a log posterior of ~100) a warm-started
                refit takes a median 6 objective evaluations instead of 8 at
                scipy's 2.2e-9. At 1e-5 it took 4, but the refit after the
                first return stopped short: regret after one rollout on all 76
                released cartpole_swingup policies went from 1.64 to 2.12.

        Returns:
            The final log posterior (NaN when there is nothing to fit).
        """
        if obs.num_returns == 0 and obs.num_sources == 0:
            return float("nan")
        self.fit_noise(obs)
        data, median = self._objective_data(obs)
        theta0, fixed = self._theta(data)
        lo_n, hi_n = math.log(1e-6), math.log(1e4)
        if self.mean_kind == "pessimistic":
            m_fix = self.pessimistic_mean(obs)
            theta0[0] = m_fix
            mean_bounds = (m_fix, m_fix)
        else:
            mean_bounds = (-20.0, 20.0)
        bounds = [
            mean_bounds,
            (lo_n, hi_n),
            (math.log(1e-3 * median), math.log(1e3 * median)),
            (lo_n, hi_n),
        ]
        n_trust = 0 if data.trust is None else data.trust.num_params(self.num_policies)
        bounds += [(lo_n, hi_n)] * (len(theta0) - 4 - n_trust)
        if n_trust:  # log tau, log u_k
            bounds += [(math.log(1e-4), math.log(1e4))] * n_trust
        theta0 = np.clip(theta0, [b[0] for b in bounds], [b[1] for b in bounds])
        f0 = evaluate(theta0, data, fixed, want_grad=False)[0]
        res = minimize(
            evaluate,
            theta0,
            args=(data, fixed),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": max_iter, "gtol": tolerance, "ftol": ftol, "maxcor": 10},
        )
        theta = res.x if np.isfinite(res.fun) and res.fun <= f0 else theta0
        self._write_theta(theta, data, fixed)
        if not data.fit_ret and not self.tie_noise:
            # No return yet: the MAP of the return noise is its prior mode.
            self._set("raw_return_noise", self.priors.return_noise[0])
        return -float(min(res.fun, f0)) if np.isfinite(res.fun) else -float(f0)
