"""The A-OPS Gaussian process over a finite set of policies.

Latent values `mu ~ GP(m, k)` over the K policies with `k` a kernel of the
policy-distance matrix (:mod:`torchrl_aops.selection.models.kernels`). Observations are OPE
estimates `rho_mk ~ N(mu_k, sigma_rho_m^2 [+ stderr_mk^2])` and episodic returns
`r_k^i ~ N(mu_k, sigma_r^2)` (the paper), `N(mu_k, v_k)` with `v_k` the
within-policy scatter pooled over similar policies (``noise="pooled"``), or
`N(mu_k, v_k)` with a per-policy variance shrunk towards `sigma_r^2`
(``noise="heteroscedastic"``).

By default each OPE source's error also has a part as smooth as the values
(`GPPriors.ope_bias`): the model lets similar policies' estimates err alike, and the likelihood
is then the dense Gaussian of :mod:`~torchrl_aops.selection.models._gp_dense`. Without
it (the paper's model):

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

import copy
import math
from typing import cast

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import AdditiveKernel, ConstantKernel, Kernel
from gpytorch.means import ConstantMean
from gpytorch.priors import NormalPrior

from ...errors import ArgumentError, ArgumentTypeError
from .._names import DEFAULT_FIT_POLICIES as DEFAULT_FIT_POLICIES
from .._names import DEFAULT_VARIANCE_BANDWIDTH as DEFAULT_VARIANCE_BANDWIDTH
from .._names import MeanModel as MeanModel
from .._names import NoiseModel as NoiseModel
from ..distances import as_distance_matrix
from ..influence import ObservationInfluence, observation_influence
from ..observations import PolicyObservations
from ..posterior import PolicyPosterior
from ._gp_fit import GPFit
from ._gp_objective import anchor, bias_influence, noise
from ._gp_objective import posterior as _posterior
from ._gp_priors import GPPriors as GPPriors
from .kernels import KernelName, PolicyDistanceKernel, policy_kernel
from .priors import InverseGammaPrior
from .trust import OPETrust

__all__ = ["GPPriors", "PolicyGP"]


def _check_gp_options(fit_policies, trust, mean, noise, variance_bandwidth, priors) -> None:
    """The checks of :class:`PolicyGP`'s options (a clear error each)."""
    if fit_policies is not None and (
        isinstance(fit_policies, bool) or not isinstance(fit_policies, int) or fit_policies < 2
    ):
        raise ArgumentError(
            f"Expected `fit_policies` to be an int >= 2 or None, got {fit_policies!r}."
        )
    if trust is not None and not isinstance(trust, OPETrust):
        raise ArgumentTypeError(
            f"Expected `trust` to be an OPETrust or None, got {type(trust).__name__}."
        )
    if mean not in ("pessimistic", "constant"):
        raise ArgumentError(f"Expected `mean` in ('pessimistic', 'constant'), got {mean!r}.")
    if noise not in ("heteroscedastic", "homoscedastic", "pooled"):
        raise ArgumentError(
            f"Expected `noise` in ('heteroscedastic', 'homoscedastic', 'pooled'), got {noise!r}."
        )
    if isinstance(variance_bandwidth, bool) or not float(variance_bandwidth) > 0:
        raise ArgumentError(
            f"Expected a positive `variance_bandwidth`, got {variance_bandwidth!r}."
        )
    if priors is not None and not isinstance(priors, GPPriors):
        raise ArgumentTypeError(f"Expected `priors` to be a GPPriors, got {type(priors).__name__}.")


class PolicyGP(GPFit):
    """Gaussian process over K policies with OPE and return observations.

    Args:
        distances: `(K, K)` policy-distance matrix.
        kernel: `"matern12+52"` (default: `0.2 * Matérn 1/2 + 0.8 * Matérn 5/2`),
            `"matern12"` (the paper), `"matern32"`, `"matern52"` or `"rbf"`
            (each `sigma_k^2 * shape(d / l)`, fitted with analytic gradients),
            or any :class:`gpytorch.kernels.Kernel` over policy indices (float
            inputs of shape `(K, 1)`, e.g. built from
            :class:`~torchrl_aops.selection.models.kernels.PolicyDistanceKernel`,
            and sums or products of them such as
            `ScaleKernel(PolicyDistanceKernel(d_a)) + ScaleKernel(PolicyDistanceKernel(d_b))`).
            A kernel object is used as given (its parameters are fitted in
            place, under the priors registered on it) through torch autograd
            over the same likelihood and priors; its values at construction
            are where each first fit starts. In both cases the covariance is
            the kernel plus a fitted constant (bias) kernel.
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
            hyper-parameters (:class:`~torchrl_aops.selection.models.trust.OPETrust`);
            None (default): one OPE noise per source (the paper).
        fit_policies: the most policies whose observations the MAP fit of
            the hyper-parameters reads (default 1000): beyond it, the fit reads
            every policy with returns and a fixed random subset of the others
            (the subset's marginal likelihood, `O(m^3)` instead of `O(K^3)` per
            evaluation), while the posterior always conditions on everything.
            None: always all. Not with `trust` (whose parameters are per policy).

    The hyper-parameters are in the units of the observations standardised at
    the last :meth:`fit` (:meth:`units`), so between refits the model in the
    returns' own units stays what that fit made it, and its posterior is
    updated exactly from the OPE-only posterior (:class:`Anchor`) in
    `O(K |R|^2)` for `|R|` policies with returns.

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

        Any GPyTorch kernel over policy indices, e.g. two distances combined:

        >>> from gpytorch.kernels import ScaleKernel
        >>> steps = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
        >>> kernel = ScaleKernel(PolicyDistanceKernel(d)) + ScaleKernel(PolicyDistanceKernel(steps))
        >>> gp = PolicyGP(d, kernel=kernel, num_ope_sources=1)
        >>> _ = gp.fit(obs)
        >>> gp.posterior(obs).mean.shape
        torch.Size([3])
    """

    def __init__(
        self,
        distances,
        *,
        kernel: KernelName | Kernel = "matern12+52",
        num_ope_sources: int = 0,
        noise: NoiseModel = "pooled",
        tie_noise: bool = False,
        learn_ope_noise: bool = True,
        priors: GPPriors | None = None,
        mean: MeanModel = "pessimistic",
        jitter: float = 1e-8,
        variance_bandwidth: float = DEFAULT_VARIANCE_BANDWIDTH,
        trust: OPETrust | None = None,
        fit_policies: int | None = DEFAULT_FIT_POLICIES,
    ):
        super().__init__()
        _check_gp_options(fit_policies, trust, mean, noise, variance_bandwidth, priors)
        self.fit_policies = fit_policies
        self.trust = trust
        self.mean_kind = mean
        self.variance_bandwidth = float(variance_bandwidth)
        self.priors = priors if priors is not None else GPPriors()
        self.noise = "homoscedastic" if tie_noise else noise
        self.tie_noise = bool(tie_noise)
        self.learn_ope_noise = bool(learn_ope_noise)
        self.num_ope_sources = int(num_ope_sources)
        self.jitter = float(jitter)
        self._build_covariance(kernel, distances)
        self.mean_module = ConstantMean(constant_prior=NormalPrior(0.0, self.priors.mean_std))
        self._register_noise()
        # Shape alpha of the per-policy return-variance prior (heteroscedastic noise).
        self.register_buffer("variance_alpha", torch.tensor(float(self.priors.variance_alpha[0])))
        self._pool_weights = None  # (K, K) weights of noise="pooled", built on first use
        # Trust parameters (models/trust.py), log values; empty without trust.
        self.register_buffer("trust_theta", torch.zeros(0, dtype=torch.float64))
        # (centre, scale) of the standardisation at the last fit; nan: none yet (see units()).
        self.register_buffer("fit_units", torch.full((2,), math.nan, dtype=torch.float64))
        self._anchor = None  # the OPE-only posterior, cached
        self.to(torch.float64)
        self._initial_kernel = None
        self._distance_unit = 1.0  # built-in kernels: distances are held in these units
        if self.is_custom_kernel:
            # Where every first fit starts (reset_hyperparameters).
            self._initial_kernel = copy.deepcopy(self.kernel.state_dict())
        # The kernel was built at the default dtype: set the distances at full precision, which
        # also caches their median (length-scale) and mean (pooling distance) and re-centres
        # the length-scale prior (set_distances and load_state_dict renew them the same way).
        self.set_distances(distances)
        self.reset_hyperparameters()

    def _build_covariance(self, kernel: KernelName | Kernel, distances) -> None:
        """`covar_module`: the kernel (a name, or a user's GPyTorch kernel) plus a bias kernel."""
        p = self.priors
        bias = ConstantKernel(constant_prior=InverseGammaPrior.from_mode(*p.bias))
        if isinstance(kernel, Kernel):
            # A user kernel: the covariance is `kernel + bias`, the kernel fitted by autograd.
            self.kernel_name = "custom"
            self.covar_module = AdditiveKernel(kernel, bias)
            self.register_buffer("policy_distances", as_distance_matrix(distances))
        elif isinstance(kernel, str):
            name = cast(KernelName, kernel)  # a name (Kernel is untyped): checked by the kernel
            with torch.no_grad():
                base = PolicyDistanceKernel(distances, name)
            self.kernel_name = name
            self.covar_module = policy_kernel(
                base.distances,
                name,
                # re-centred on the median distance by set_distances in __init__
                lengthscale_prior=InverseGammaPrior.from_mode(*p.lengthscale),
                outputscale_prior=InverseGammaPrior.from_mode(*p.outputscale),
                bias_prior=InverseGammaPrior.from_mode(*p.bias),
            )
        else:
            raise ArgumentTypeError(
                "Expected `kernel` to be a kernel name or a gpytorch.kernels.Kernel, got "
                f"{type(kernel).__name__}."
            )

    def _register_noise(self) -> None:
        """The OPE and return noise variances (one per OPE source, one shared) and their priors."""
        p = self.priors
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
        # The nugget: registered whether or not the priors use one, so every state has it
        # (its prior is read by the objective, from `priors.nugget`).
        self.register_parameter("raw_nugget", torch.nn.Parameter(torch.zeros(1)))
        self.register_constraint("raw_nugget", GreaterThan(1e-6))
        # Each OPE source's bias share (models/_gp_dense.py), registered alike.
        self.register_parameter("raw_ope_bias", torch.nn.Parameter(torch.zeros(m)))
        self.register_constraint("raw_ope_bias", GreaterThan(1e-6))

    # ------------------------------------------------------------------ the model
    def covariance(self) -> torch.Tensor:
        """Prior covariance `(K, K)` in standardised units (the kernel, bias and nugget)."""
        x = torch.arange(self.num_policies, dtype=torch.float64).unsqueeze(-1)
        with torch.no_grad(), gpytorch.settings.lazily_evaluate_kernels(False):
            cov = self.covar_module(x, x).to_dense()
            return cov + float(self.nugget) * torch.eye(self.num_policies, dtype=cov.dtype)

    def noise_variances(self, obs: PolicyObservations) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation noise variances in standardised units.

        Returns:
            `(M, K)` OPE noise variances and `(K,)` per-policy return variances.
        """
        data = self._objective_data(obs)
        theta, fixed = self._theta(data)
        nz = noise(theta, data, fixed)
        return torch.from_numpy(nz.ope_var), torch.from_numpy(nz.ret_var)

    def posterior(self, obs: PolicyObservations) -> PolicyPosterior:
        """Posterior over the K policy values, in the observations' units."""
        centre, scale = self.units(obs)
        data = self._objective_data(obs)
        theta, fixed = self._theta(data)
        key = (theta.tobytes(), data.ope.tobytes(), data.mask.tobytes(), data.known_var.tobytes())
        if self._anchor is None or self._anchor[0] != key:
            self._anchor = (key, anchor(theta, data, fixed, self.jitter))
        mean, var, cov_fn = _posterior(theta, data, fixed, self.jitter, self._anchor[1])

        def covariance() -> torch.Tensor:
            return torch.from_numpy(cov_fn()) * scale**2

        return PolicyPosterior(
            centre + scale * torch.from_numpy(mean),
            variance=scale**2 * torch.from_numpy(var),
            covariance_fn=covariance,
        )

    def observation_influence(
        self, obs: PolicyObservations, posterior: PolicyPosterior | None = None
    ) -> ObservationInfluence:
        """The weight of each kind of observation in each policy's posterior mean.

        Each OPE estimate and each policy's returns weigh `Σ_kj lambda` in policy
        `k`'s mean (:mod:`torchrl_aops.selection.influence`), with `Σ` the posterior
        covariance and `lambda` the observation's precision, the fitted OPE noise
        (with the trust model's multipliers and the known standard errors) and the
        return noise of :meth:`noise_variances`. `posterior`: :meth:`posterior` of `obs`,
        if the caller has it (its covariance is the `O(K^3)` part).
        """
        data = self._objective_data(obs)
        if data.fit_bias:  # the observations are correlated: the weights of K_:z C⁻¹
            theta, fixed = self._theta(data)
            own, other, ope = (torch.from_numpy(a) for a in bias_influence(theta, data, fixed))
            return ObservationInfluence(own_returns=own, other_returns=other, ope=ope)
        _, scale = self.units(obs)
        ope_var, ret_var = self.noise_variances(obs)
        ope_prec = torch.where(torch.isnan(obs.ope), 0.0, 1.0 / ope_var)
        post = self.posterior(obs) if posterior is None else posterior
        cov = post.covariance / scale**2
        ret_prec = torch.where(obs.count > 0, obs.count / ret_var, 0.0)
        return observation_influence(cov, ope_prec, ret_prec)
