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
from dataclasses import asdict, dataclass
from typing import Literal

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import AdditiveKernel, ConstantKernel, Kernel
from gpytorch.means import ConstantMean
from gpytorch.priors import NormalPrior
from scipy.optimize import minimize

from ...errors import ArgumentError, ArgumentTypeError
from ..distances import as_distance_matrix
from ..influence import ObservationInfluence, observation_influence
from ..observations import PolicyObservations
from ..posterior import PolicyPosterior
from ._gp_objective import (
    Anchor,
    DistanceCovariance,
    KernelCovariance,
    ObjectiveData,
    anchor,
    bias_influence,
    evaluate,
    noise,
    unpack,
)
from ._gp_objective import posterior as _posterior
from .kernels import (
    KernelName,
    PolicyDistanceKernel,
    mean_distance,
    median_distance,
    policy_kernel,
)
from .noise import fit_variance_prior, pooled_variances, pooling_weights
from .priors import InverseGammaPrior
from .trust import OPETrust

__all__ = ["GPPriors", "PolicyGP"]

NoiseModel = Literal["heteroscedastic", "homoscedastic", "pooled"]
MeanModel = Literal["pessimistic", "constant"]


_OPTIONAL_PRIORS = ("nugget", "ope_bias")  # None: the model has no such term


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
        ope_noise: (mode, alpha) of each OPE source's independent noise variance (in units
            of the spread of the observed values). Mode 0.1 beside the OPE bias: most of an
            estimator's error is shared with the policies that act alike (`ope_bias`), and
            what is left per policy is small. Without the bias (the paper's model), mode 1
            was the choice: on the released cartpole_swingup policies FQE's squared error is
            0.35 of the OPE variance over all 76 but 0.66 over its top 10, where the choice
            is made.
        return_noise: (mode, alpha) of the return noise variance `sigma_r^2`.
        nugget: (mode, alpha) of a nugget `tau^2`: the variance of each policy's own part
            of its value, which its own OPE estimates and returns see and similar
            policies' do not (the prior covariance is `kernel + bias + tau^2 I`). None
            (default): no nugget. With one the GP borrows less between similar policies
            and its intervals widen: on the released cartpole_swingup policies mode 0.3
            lifts the 90% coverage of the policies not yet rolled out from 0.68 to 0.87,
            but raises the regret at 25 rollouts from 0.63 to 1.58 (docs/design.md,
            "Calibration: what was tried").
        ope_bias: (mode, alpha) of each OPE source's bias share `r_s`: the source's error
            is a GP of `r_s` times the value kernel (as smooth over the policies as their
            values) plus the independent `ope_noise`: similar policies' estimates may err
            alike, and averaging them does not cancel that part
            (:mod:`~torchrl_aops.selection.models._gp_dense`). None: independent OPE noise
            (the paper's model, with `ope_noise=(1.0, 5.0)`). On the released
            cartpole_swingup policies (K=50) the must-beat gate's claims of
            P(value > V) >= 0.95 held for 0.969 instead of 0.920 (seeds 5000-5099), and the
            regret at 5 and 10 rollouts fell from 2.83 and 2.31 to 1.70 and 1.33 while at 1
            rollout it rose from 2.78 to 3.81 (seeds 805-904; docs/design.md, "The OPE bias
            share").
    """

    outputscale: tuple[float, float] = (0.5, 2.0)
    bias: tuple[float, float] = (0.1, 2.0)
    lengthscale: tuple[float, float] = (1.0, 2.0)
    ope_noise: tuple[float, float] = (0.1, 5.0)
    return_noise: tuple[float, float] = (0.1, 0.5)
    nugget: tuple[float, float] | None = None
    ope_bias: tuple[float, float] | None = (0.3, 2.0)
    mean_std: float = 1.0
    variance_alpha: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("outputscale", "bias", "lengthscale", "ope_noise", "return_noise",
                     "nugget", "ope_bias", "variance_alpha"):  # fmt: skip
            value = getattr(self, name)
            if value is None and name in _OPTIONAL_PRIORS:
                continue
            if not (
                isinstance(value, (tuple, list))
                and len(value) == 2
                and all(_positive_number(v) for v in value)
            ):
                none = " or None" if name in _OPTIONAL_PRIORS else ""
                raise ArgumentError(
                    f"Expected `{name}` to be a pair (mode, alpha) of positive finite numbers"
                    f"{none}, got {value!r}.",
                    argument=name,
                )
            object.__setattr__(self, name, (float(value[0]), float(value[1])))
        if not _positive_number(self.mean_std):
            raise ArgumentError(
                f"Expected `mean_std` to be a positive finite number, got {self.mean_std!r}."
            )

    def to_dict(self) -> dict[str, float | list[float]]:
        """Plain data (floats and lists), e.g. for a `weights_only` snapshot."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, state: dict) -> GPPriors:
        """The priors of :meth:`to_dict`."""
        if not isinstance(state, dict):
            raise ArgumentTypeError(f"Expected `priors` as a dict, got {type(state).__name__}.")
        unknown = sorted(set(state) - set(cls.__dataclass_fields__))
        if unknown:
            raise ArgumentError(f"Unknown GPPriors fields {unknown}.")
        return cls(**{k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in state.items()})


def _inverse_gamma(mode_alpha: tuple[float, float]) -> tuple[float, float]:
    """`(alpha, beta)` of the inverse gamma of this `(mode, alpha)`."""
    mode, alpha = mode_alpha
    return alpha, mode * (alpha + 1.0)


def _positive_number(v: object) -> bool:
    return (
        isinstance(v, (int, float, np.floating, np.integer))
        and not isinstance(v, bool)
        and math.isfinite(float(v))
        and float(v) > 0
    )


# Pooling distance of noise="pooled", as a fraction of the mean policy distance.
DEFAULT_VARIANCE_BANDWIDTH = 0.2

# Policies in the hyper-parameter fit beyond which it uses a subset (docs/scale.md).
DEFAULT_FIT_POLICIES = 1000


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


class PolicyGP(gpytorch.Module):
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
        self._anchor: tuple[tuple, Anchor] | None = None  # the OPE-only posterior, cached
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

    def _build_covariance(self, kernel, distances) -> None:
        """`covar_module`: the kernel (a name, or a user's GPyTorch kernel) plus a bias kernel."""
        p = self.priors
        bias = ConstantKernel(constant_prior=InverseGammaPrior.from_mode(*p.bias))
        if isinstance(kernel, Kernel):
            # A user kernel: the covariance is `kernel + bias`, the kernel fitted by autograd.
            self.kernel_name = "custom"
            self.covar_module = AdditiveKernel(kernel, bias)
            self.register_buffer("policy_distances", as_distance_matrix(distances))
        elif isinstance(kernel, str):
            with torch.no_grad():
                base = PolicyDistanceKernel(distances, kernel)
            self.kernel_name = kernel
            self.covar_module = policy_kernel(
                base.distances,
                kernel,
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

    # ------------------------------------------------------------------ parameters
    @property
    def is_custom_kernel(self) -> bool:
        """Whether the kernel is a user's GPyTorch kernel (fitted by autograd)."""
        return self.kernel_name == "custom"

    @property
    def kernel(self) -> Kernel:
        """The covariance without the bias: `ScaleKernel(PolicyDistanceKernel)` or the user's."""
        return self.covar_module.kernels[0]

    @property
    def distance_kernel(self) -> PolicyDistanceKernel:
        """The :class:`PolicyDistanceKernel` of a built-in kernel."""
        if self.is_custom_kernel:
            raise AttributeError("A PolicyGP with a custom kernel has no built-in distance_kernel.")
        return self.covar_module.kernels[0].base_kernel

    @property
    def distances(self) -> torch.Tensor:
        """The `(K, K)` policy distances (of the length-scale prior and the noise pooling).

        With a built-in kernel, in units of a power of two when the median
        distance is beyond `2^±20` (the length-scale is then in those units too).
        """
        if self.is_custom_kernel:
            return self.policy_distances
        return self.distance_kernel.distances

    @property
    def num_policies(self) -> int:
        return self.distances.shape[0]

    @property
    def ope_noise(self) -> torch.Tensor:
        if self.tie_noise:
            return self.return_noise.expand(max(self.num_ope_sources, 1))
        return self.raw_ope_noise_constraint.transform(self.raw_ope_noise)

    @property
    def return_noise(self) -> torch.Tensor:
        return self.raw_return_noise_constraint.transform(self.raw_return_noise)

    @property
    def nugget(self) -> torch.Tensor:
        """The nugget `tau^2` (standardised units; 0 when the priors have none)."""
        if self.priors.nugget is None:
            return torch.zeros(1, dtype=torch.float64)
        return self.raw_nugget_constraint.transform(self.raw_nugget)

    @property
    def ope_bias(self) -> torch.Tensor:
        """`(M,)` each OPE source's bias share `r_s` (0 when the priors have no `ope_bias`)."""
        if self.priors.ope_bias is None:
            return torch.zeros(max(self.num_ope_sources, 1), dtype=torch.float64)
        return self.raw_ope_bias_constraint.transform(self.raw_ope_bias)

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

        `scale` converts the raw-unit noise of 1000 to standardised units. A
        custom kernel goes back to its values at construction.
        """
        noise = min(max(1000.0 / scale**2, 1e-3), 1e3)
        with torch.no_grad():
            if self.is_custom_kernel:
                self.kernel.load_state_dict(self._initial_kernel)
            else:
                self.distance_kernel.lengthscale = self._median
                self.covar_module.kernels[0].outputscale = 1.0
            self.covar_module.kernels[1].constant = torch.tensor(
                10.0 / scale**2, dtype=torch.float64
            )
            self.mean_module.constant.zero_()
            self.fit_units.fill_(math.nan)
        self._set("raw_ope_noise", noise)
        self._set("raw_return_noise", noise)
        self._set("raw_nugget", self.priors.nugget[0] if self.priors.nugget is not None else 1e-3)
        bias_share = self.priors.ope_bias
        self._set("raw_ope_bias", bias_share[0] if bias_share is not None else 1e-3)
        self._anchor = None

    def hyperparameters(self) -> dict[str, float | list[float]]:
        """Current hyper-parameters in standardised units (for logs and reports).

        A custom kernel's parameters are listed by name (`"kernel.<name>"`,
        constrained values).
        """
        with torch.no_grad():
            out: dict[str, float | list[float]] = {"mean": float(self.mean_module.constant)}
            if self.is_custom_kernel:
                for name, raw, constraint in self.kernel.named_parameters_and_constraints():
                    value = raw if constraint is None else constraint.transform(raw)
                    key = ".".join(part.removeprefix("raw_") for part in name.split("."))
                    out[f"kernel.{key}"] = value.flatten().tolist()
            else:
                out["outputscale"] = float(self.covar_module.kernels[0].outputscale)
                out["lengthscale"] = float(self.distance_kernel.lengthscale)
            out.update(
                {
                    "bias": float(self.covar_module.kernels[1].constant),
                    "nugget": float(self.nugget),
                    "ope_bias": self.ope_bias.tolist(),
                    "ope_noise": self.ope_noise.tolist(),
                    "return_noise": float(self.return_noise),
                    "variance_alpha": float(self.variance_alpha),
                    "ope_noise_multipliers": self.trust_multipliers().tolist(),
                }
            )
            return out

    # ------------------------------------------------------------------ trust (models/trust.py)
    def _trust_block(self) -> np.ndarray:
        """The trust parameters for the current number of policies."""
        if self.trust_theta.numel() == 0:
            return self.trust.initial(self.num_policies)
        return self.trust.resize(self.trust_theta.numpy(), self.num_policies)

    def trust_multipliers(self) -> torch.Tensor:
        """`(K,)` current multipliers of each policy's OPE noise (ones without `trust`)."""
        if self.trust is None:
            return torch.ones(self.num_policies, dtype=torch.float64)
        return torch.from_numpy(self.trust.multipliers(self._trust_block(), self.num_policies))

    def set_distances(self, distances) -> None:
        """Swap in a new `(K', K')` distance matrix and re-centre the length-scale prior.

        Raises:
            ValueError: with a custom kernel, a different number of policies
                (the kernel's own inputs cannot be extended here).
        """
        if self.is_custom_kernel:
            d = as_distance_matrix(distances)
            if d.shape != self.policy_distances.shape:
                raise ArgumentError(
                    "Cannot change the number of policies of a model with a custom GPyTorch "
                    f"kernel (from {self.policy_distances.shape[0]} to {d.shape[0]}): its "
                    "kernel's inputs cover the original policies only; build a new selector "
                    "with the extended kernel (and replay the returns)."
                )
            self.policy_distances = d
        else:
            d = as_distance_matrix(distances)
            # Distances far from 1 (1e-300, 1e300) are rescaled by a power of two, exactly,
            # so the length-scale and its prior stay representable; the kernel only sees
            # `d / lengthscale`, so nothing else changes.
            median = median_distance(d)
            if not 2.0**-20 <= median / self._distance_unit <= 2.0**20:
                self._distance_unit = 2.0 ** round(math.log2(median))
            self.distance_kernel.set_distances(d / self._distance_unit)
        self._distances_changed()

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Load parameters and buffers, the distances too, and renew what derives from them."""
        state_dict = dict(state_dict)
        # The trust block's length follows K and the trust kind; states saved before it existed
        # have none (the current one is kept).
        trust_theta = state_dict.pop("trust_theta", None)
        state_dict["trust_theta"] = self.trust_theta
        # States saved before the fit's units were kept standardise by the observations.
        state_dict.setdefault("fit_units", torch.full((2,), math.nan, dtype=torch.float64))
        # States saved before the nugget existed had none: the smallest one, until a refit.
        state_dict.setdefault("raw_nugget", torch.full((1,), -20.0, dtype=torch.float64))
        # ... and before the OPE bias: none either (the smallest share), until a refit.
        m = max(self.num_ope_sources, 1)
        state_dict.setdefault("raw_ope_bias", torch.full((m,), -20.0, dtype=torch.float64))
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        if trust_theta is not None:
            self.trust_theta = trust_theta.detach().clone().to(torch.float64)
        self._distances_changed()
        return out

    def _distances_changed(self) -> None:
        """Re-centre the length-scale prior and drop the caches built from the distances."""
        d = self.distances
        median = self._median = median_distance(d)
        self._mean_distance = mean_distance(d)
        self._pool_weights = None
        self._anchor = None
        self._subset_order = None
        if self.is_custom_kernel:
            return
        k = self.distance_kernel
        p = self.priors
        prior = InverseGammaPrior.from_mode(p.lengthscale[0] * median, p.lengthscale[1])
        # Registered again, not just assigned: GPyTorch's `named_priors` reads the registry,
        # which a plain attribute assignment leaves holding the old prior.
        k.register_prior(
            "lengthscale_prior",
            prior.to(torch.float64),
            k._lengthscale_param,
            k._lengthscale_closure,
        )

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

    def _pooled(self, obs: PolicyObservations, scale: float) -> np.ndarray:
        """Pooled return variances in standardised units (nan: the shared sigma_r^2)."""
        if self._pool_weights is None:
            bandwidth = self.variance_bandwidth * self._mean_distance
            self._pool_weights = pooling_weights(self.distances.numpy(), bandwidth)
        count = obs.count.numpy()
        # Only policies with returns use theirs (the others' returns weigh nothing).
        return pooled_variances(
            self._pool_weights, count, (obs.m2 / scale**2).numpy(), rows=np.flatnonzero(count > 0)
        )

    def fit_noise(self, obs: PolicyObservations) -> None:
        """Empirical-Bayes fit of how much return noise differs between policies."""
        if self.noise != "heteroscedastic" or not bool((obs.count > 1).any()):
            return
        _, scale = self.units(obs)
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

    def log_posterior(self, obs: PolicyObservations) -> float:
        """Unnormalised log posterior of the current hyper-parameters (the MAP objective).

        The log density of every observation (OPE values and returns) plus the
        hyper-parameters' log priors, in standardised units.
        """
        data = self._objective_data(obs)
        theta, fixed = self._theta(data)
        return -float(evaluate(theta, data, fixed, want_grad=False)[0])

    def units(self, obs: PolicyObservations) -> tuple[float, float]:
        """`(centre, scale)` of the standardised units: the last fit's, else `obs`'s own."""
        centre, scale = self.fit_units.tolist()
        if math.isnan(centre):
            return obs.location_scale()
        return centre, scale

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

    # ------------------------------------------------------------------ fitting
    def _covariance_term(self, idx: np.ndarray | None = None):
        if self.is_custom_kernel:
            return KernelCovariance(self.kernel, self.num_policies, indices=idx)
        p = self.priors
        kern = self.distance_kernel
        lprior = kern.lengthscale_prior
        d = kern.distances.numpy()
        return DistanceCovariance(
            d if idx is None else d[np.ix_(idx, idx)],
            kern.components,
            p_out=(p.outputscale[1], p.outputscale[0] * (p.outputscale[1] + 1.0)),
            p_len=(float(lprior.concentration), float(lprior.rate)),
        )

    def fit_subset(self, obs: PolicyObservations) -> np.ndarray | None:
        """The policies whose observations the MAP fit reads (None: all; see `fit_policies`).

        Every policy with returns, and a fixed random `fit_policies` of the
        others (the same ones at every refit, so warm starts stay warm).
        """
        k = self.num_policies
        if self.fit_policies is None or k <= self.fit_policies or self.trust is not None:
            return None
        if self._subset_order is None:
            self._subset_order = np.random.default_rng(0).permutation(k)
        fill = self._subset_order[: self.fit_policies]
        return np.union1d(fill, np.flatnonzero(obs.count.numpy() > 0))

    def _objective_data(
        self, obs: PolicyObservations, idx: np.ndarray | None = None
    ) -> ObjectiveData:
        """The observations in standardised units; `idx`: of these policies only."""
        centre, scale = self.units(obs)
        ope = ((obs.ope - centre) / scale).numpy()
        mask = (~np.isnan(ope)).astype(np.float64)
        known = np.zeros_like(ope)
        if obs.ope_stderr is not None:
            known = np.nan_to_num((obs.ope_stderr.numpy() / scale) ** 2)
        p = self.priors
        m = obs.num_sources
        fit_ope = m > 0 and not self.tie_noise and (obs.ope_stderr is None or self.learn_ope_noise)
        fit_ret = self.tie_noise and m > 0 or obs.num_returns > 0
        pooled = self._pooled(obs, scale) if self.noise == "pooled" else None
        count, rbar = obs.count.numpy(), ((obs.mean - centre) / scale).numpy()
        m2 = (obs.m2 / scale**2).numpy()
        ope = np.nan_to_num(ope)
        if idx is not None:
            ope, mask, known = ope[:, idx], mask[:, idx], known[:, idx]
            count, rbar, m2 = count[idx], rbar[idx], m2[idx]
            pooled = None if pooled is None else pooled[idx]
        return ObjectiveData(
            covariance=self._covariance_term(idx),
            ope=ope,
            mask=mask,
            known_var=known,
            count=count,
            rbar=rbar,
            m2=m2,
            hetero_alpha=float(self.variance_alpha) if self.noise == "heteroscedastic" else None,
            tie=self.tie_noise,
            learn_ope=self.learn_ope_noise or obs.ope_stderr is None,
            fit_ope=fit_ope,
            fit_ret=fit_ret,
            p_bias=(p.bias[1], p.bias[0] * (p.bias[1] + 1.0)),
            p_ope=(p.ope_noise[1], p.ope_noise[0] * (p.ope_noise[1] + 1.0)),
            p_ret=(p.return_noise[1], p.return_noise[0] * (p.return_noise[1] + 1.0)),
            mean_std=p.mean_std,
            pooled_var=pooled,
            trust=self.trust if self.trust is not None and m > 0 else None,
            p_nugget=None if p.nugget is None else _inverse_gamma(p.nugget),
            p_ope_bias=None if p.ope_bias is None else _inverse_gamma(p.ope_bias),
        )

    def _theta(self, data: ObjectiveData) -> tuple[np.ndarray, dict]:
        h = self.hyperparameters()
        theta = [h["mean"]]
        if self.is_custom_kernel:
            theta.extend(data.covariance.values().tolist())
        else:
            theta.extend([math.log(h["outputscale"]), math.log(h["lengthscale"])])
        theta.append(math.log(h["bias"]))
        if data.p_nugget is not None:
            theta.append(math.log(h["nugget"]))
        m = data.ope.shape[0]
        if data.fit_bias:
            theta.extend(np.log(np.asarray(h["ope_bias"][:m])).tolist())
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
        bias_kernel = self.covar_module.kernels[1]
        with torch.no_grad():
            self.mean_module.constant.fill_(float(p["mean"]))
        if self.is_custom_kernel:
            data.covariance.write(p["kernel"])
        else:
            self._set("raw_outputscale", math.exp(p["kernel"][0]), self.kernel)
            self._set("raw_lengthscale", math.exp(p["kernel"][1]), self.distance_kernel)
        self._set("raw_constant", p["bias"], bias_kernel)
        if data.p_nugget is not None:
            self._set("raw_nugget", p["nugget"])
        if data.fit_bias:
            full = self.ope_bias.detach().clone()
            full[: data.ope.shape[0]] = torch.as_tensor(np.asarray(p["ope_bias"]))
            self._set("raw_ope_bias", full)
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
        warm_start: bool = True,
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
            warm_start: start from the current values; False starts from
                :meth:`reset_hyperparameters` at the observations' scale.

        Returns:
            The final log posterior (NaN when there is nothing to fit).
        """
        if not warm_start:
            self.reset_hyperparameters(obs.location_scale()[1])
        if obs.num_returns == 0 and obs.num_sources == 0:
            return float("nan")
        self._anchor = None
        with torch.no_grad():
            self.fit_units.copy_(torch.tensor(obs.location_scale(), dtype=torch.float64))
        self.fit_noise(obs)
        data = self._objective_data(obs, self.fit_subset(obs))
        median = self._median
        theta0, fixed = self._theta(data)
        lo_n, hi_n = math.log(1e-6), math.log(1e4)
        if self.mean_kind == "pessimistic":
            m_fix = self.pessimistic_mean(obs)
            theta0[0] = m_fix
            mean_bounds = (m_fix, m_fix)
        else:
            mean_bounds = (-20.0, 20.0)
        bounds: list[tuple[float | None, float | None]] = [mean_bounds]
        if self.is_custom_kernel:
            bounds += [(None, None)] * data.covariance.num_params  # raw: unconstrained
        else:
            bounds += [(lo_n, hi_n), (math.log(1e-3 * median), math.log(1e3 * median))]
        n_trust = 0 if data.trust is None else data.trust.num_params(self.num_policies)
        bounds += [(lo_n, hi_n)] * (len(theta0) - len(bounds) - n_trust)
        bounds += [(math.log(1e-4), math.log(1e4))] * n_trust  # log tau, log u_k
        lower = [-math.inf if b[0] is None else b[0] for b in bounds]
        upper = [math.inf if b[1] is None else b[1] for b in bounds]
        theta0 = np.clip(theta0, lower, upper)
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
