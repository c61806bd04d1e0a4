"""`SelectorConfig`: every setting of an `ActivePolicySelector`, each default and check once.

The selector is its data (distances, OPE estimates, returns) and these
settings. The settings are a frozen dataclass that checks itself when it is
made, so a config that exists is a valid one, and two runs are run alike
exactly when their configs are equal. :func:`make_model` and
:func:`make_acquisition` are the model and the acquisition a config makes:
pure functions of what they are given, with no state of their own.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
import sys
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from ..errors import ArgumentError, ArgumentTypeError
from . import _checks
from ._names import (
    ACQUISITION_NAMES,
    CUSTOM_KERNEL,
    DEFAULT_EPSILON,
    DEFAULT_FIT_POLICIES,
    DEFAULT_SQRT_BETA,
    DEFAULT_VARIANCE_BANDWIDTH,
    KERNEL_NAMES,
    MEAN_NAMES,
    MODEL_NAMES,
    NOISE_NAMES,
    TRUST_NAMES,
    AcquisitionName,
    KernelName,
    MeanModel,
    ModelName,
    NoiseModel,
    TrustName,
)
from .models._gp_priors import GPPriors
from .models._trust_priors import TrustPriors

if TYPE_CHECKING:  # the model side imports torch and GPyTorch: only where a model is made
    import torch
    from gpytorch.kernels import Kernel

    from .acquisition import Acquisition
    from .models.base import PolicyModel

__all__ = ["ModelName", "SelectorConfig", "make_acquisition", "make_model"]


@dataclass(frozen=True, kw_only=True)
class SelectorConfig:
    """The settings of an :class:`~torchrl_aops.selection.selector.ActivePolicySelector`.

    Every field is checked when the config is made (a `ValueError` or
    `TypeError` naming the field, what it expects and what it got), and
    normalised (numbers to `float` / `int`, `independent_prior` to a tuple).
    `dataclasses.replace(config, sqrt_beta=3.0)` makes a changed copy, checked
    the same way.

    Attributes:
        model: `"gp"` (A-OPS) or `"independent"` (the paper's `Ind`).
        acquisition: `"ucb"`, `"uniform"`, `"ei"`, `"thompson"` or
            `"epsilon_greedy"` (:data:`~torchrl_aops.selection.acquisition.ACQUISITIONS`).
        seed: seed of the selector's random choices.
        kernel: GP kernel of the distances: `"matern12+52"` (default,
            `0.2 * Matérn 1/2 + 0.8 * Matérn 5/2`), `"matern12"` (the paper),
            `"matern32"`, `"matern52"`, `"rbf"`; `"custom"` says that the
            selector was given a :class:`gpytorch.kernels.Kernel` object
            (pass the object itself to the selector, `kernel=`).
        noise: `"pooled"` (default: each policy's return variance is the
            scatter of its own and similar policies' returns, pooled with
            weights `exp(-d / (variance_bandwidth * mean distance))`, zero
            beyond 6 such bandwidths, and widened to the Student-t variance
            of an estimate with that few degrees of freedom; the shared,
            fitted variance until there is nearby scatter),
            `"homoscedastic"` (one return variance, the paper) or
            `"heteroscedastic"` (per-policy return variances shrunk to a
            shared one by empirical Bayes).
        variance_bandwidth: pooling distance of `noise="pooled"`, as a
            fraction of the mean policy distance.
        tie_noise: one noise variance for OPE and returns (the released code).
        sqrt_beta: UCB exploration weight (5 in the paper).
        epsilon: exploration rate of `"epsilon_greedy"`.
        initial_random: without OPE, the first suggestions that are uniform.
        refit_max_iter: L-BFGS iterations of the warm-started MAP refit after
            each observation (the first fit runs to convergence).
        refit_every: refit the hyper-parameters every this many observations
            (the posterior itself is always updated, exactly). None: every
            observation up to 200 policies, every `K // 100` beyond.
        fit_policies: the most policies whose observations the hyper-parameter
            fit reads (default 1000; every policy with returns and a fixed
            random subset of the others beyond it; None: all). The posterior
            always conditions on every observation. Not used with `ope_trust`
            other than `"shared"`. See `docs/scale.md`.
        priors: GP hyper-parameter priors, see
            :class:`~torchrl_aops.selection.models.gp.GPPriors` (None: its defaults).
        prior_mean: `"pessimistic"` (GP prior mean at the lowest observed
            value; default) or `"constant"` (fitted, the paper).
        independent_prior: `(alpha, beta)` of the independent model's noise prior.
        ope_trust: how each policy's OPE noise may differ (GP only; see
            :mod:`torchrl_aops.selection.models.trust`): `"shared"` (default:
            one noise per OPE source, the paper), `"support"` (the noise grows
            with the selector's `ope_support`, the growth fitted), `"outlier"`
            (a heavy-tailed, per-policy multiplier) or `"support+outlier"`.
        trust_priors: priors of the trust parameters, see
            :class:`~torchrl_aops.selection.models.trust.TrustPriors` (None:
            its defaults).

    Examples:
        >>> config = SelectorConfig(sqrt_beta=3)
        >>> config.sqrt_beta, config.model
        (3.0, 'gp')
        >>> SelectorConfig.from_dict(config.to_dict()) == config
        True
        >>> SelectorConfig(noise="loud")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.ArgumentError: Expected `noise` in ('heteroscedastic', ...), got 'loud'.
    """

    model: ModelName = "gp"
    acquisition: AcquisitionName = "ucb"
    seed: int = 0
    kernel: KernelName | Literal["custom"] = "matern12+52"
    noise: NoiseModel = "pooled"
    variance_bandwidth: float = DEFAULT_VARIANCE_BANDWIDTH
    tie_noise: bool = False
    sqrt_beta: float = DEFAULT_SQRT_BETA  # the acquisitions' own defaults: 5 (the paper)
    epsilon: float = DEFAULT_EPSILON
    initial_random: int = 5
    refit_max_iter: int = 10
    refit_every: int | None = None
    fit_policies: int | None = DEFAULT_FIT_POLICIES
    priors: GPPriors | None = None
    prior_mean: MeanModel = "pessimistic"
    independent_prior: tuple[float, float] = (1.0, 1000.0)
    ope_trust: TrustName = "shared"
    trust_priors: TrustPriors | None = None

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("model", _checks.choice(self.model, "model", MODEL_NAMES))
        put("acquisition", _check_acquisition(self.acquisition))
        # Each refit's generator is seeded `seed * 1_000_003 + returns`: within 64 bits.
        put("seed", _checks.integer(self.seed, "seed", lo=-(2**43), hi=2**43))
        put("kernel", _check_kernel_name(self.kernel))
        put("noise", _checks.choice(self.noise, "noise", NOISE_NAMES))
        put("variance_bandwidth", _check_bandwidth(self.variance_bandwidth))
        put("tie_noise", _checks.boolean(self.tie_noise, "tie_noise"))
        put("sqrt_beta", _checks.real(self.sqrt_beta, "sqrt_beta", lo=0.0))
        put("epsilon", _checks.real(self.epsilon, "epsilon", lo=0.0, hi=1.0))
        put("initial_random", _checks.integer(self.initial_random, "initial_random", lo=0))
        put("refit_max_iter", _checks.integer(self.refit_max_iter, "refit_max_iter", lo=1))
        if self.refit_every is not None:
            put("refit_every", _checks.integer(self.refit_every, "refit_every", lo=1))
        if self.fit_policies is not None:
            put("fit_policies", _checks.integer(self.fit_policies, "fit_policies", lo=2))
        _check_instance(self.priors, "priors", GPPriors)
        put("prior_mean", _checks.choice(self.prior_mean, "prior_mean", MEAN_NAMES))
        put("independent_prior", _check_independent_prior(self.independent_prior))
        put("ope_trust", _checks.choice(self.ope_trust, "ope_trust", TRUST_NAMES))
        _check_instance(self.trust_priors, "trust_priors", TrustPriors)

    # ------------------------------------------------------------------ plain data
    def to_dict(self) -> dict[str, Any]:
        """The settings as plain data (str, numbers, lists, dicts, None), e.g. for JSON."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["independent_prior"] = list(self.independent_prior)
        out["priors"] = None if self.priors is None else self.priors.to_dict()
        tp = self.trust_priors
        out["trust_priors"] = (
            None
            if tp is None
            else {"support_growth": list(tp.support_growth), "outlier_shape": tp.outlier_shape}
        )
        return out

    @classmethod
    def from_dict(cls, options: dict[str, Any]) -> SelectorConfig:
        """The config of :meth:`to_dict` (a missing field takes its default).

        `priors` and `trust_priors` may be dicts of their fields or the
        dataclasses themselves.

        Raises:
            TypeError: `options` is not a dict, or a field has the wrong type.
            ValueError: an unknown field or a bad value.
        """
        if not isinstance(options, dict):
            raise ArgumentTypeError(
                f"Expected selector options as a dict, got {type(options).__name__}."
            )
        unknown = sorted(set(options) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ArgumentError(
                f"Unknown selector options {unknown}; expected fields of SelectorConfig."
            )
        options = dict(options)
        if isinstance(options.get("priors"), dict):
            options["priors"] = GPPriors.from_dict(options["priors"])
        tp = options.get("trust_priors")
        if isinstance(tp, dict):
            unknown = sorted(set(tp) - set(TrustPriors.__dataclass_fields__))
            if unknown:
                raise ArgumentError(f"Unknown TrustPriors fields {unknown} in `trust_priors`.")
            fields: dict[str, Any] = dict(tp)
            if "support_growth" in fields:
                fields["support_growth"] = tuple(fields["support_growth"])
            options["trust_priors"] = TrustPriors(**fields)
        return cls(**options)

    def __getitem__(self, name: str) -> Any:
        """Deprecated: `selector.config` was a dict; read its fields as attributes."""
        warnings.warn(
            f"`selector.config[{name!r}]` is deprecated (the config is a SelectorConfig since "
            f"0.2); use `selector.config.{name}`. Item access goes in 0.3.",
            DeprecationWarning,
            stacklevel=2,
        )
        if not isinstance(name, str) or name not in self.__dataclass_fields__:
            raise KeyError(name)
        return getattr(self, name)


def _check_acquisition(name) -> str:
    if isinstance(name, str) and name in ACQUISITION_NAMES:
        return name
    from .acquisition import check_acquisition  # the registry itself (torch) for the rest

    return check_acquisition(name)


def _is_gpytorch_kernel(value) -> bool:
    """Whether `value` is a GPyTorch kernel (a kernel object means GPyTorch is imported)."""
    module = sys.modules.get("gpytorch.kernels")
    return module is not None and isinstance(value, module.Kernel)


def _check_kernel_name(kernel) -> str:
    if _is_gpytorch_kernel(kernel):
        raise ArgumentTypeError(
            "Expected `kernel` to be a kernel name in a SelectorConfig, got a GPyTorch kernel "
            "object; pass the object to ActivePolicySelector(kernel=...) instead."
        )
    if not isinstance(kernel, str) or (kernel not in KERNEL_NAMES and kernel != CUSTOM_KERNEL):
        raise ArgumentError(f"Expected `kernel` in {sorted(KERNEL_NAMES)}, got {kernel!r}.")
    return kernel


def _check_bandwidth(bandwidth) -> float:
    if (
        isinstance(bandwidth, (bool, np.bool_))
        or not isinstance(bandwidth, numbers.Real)
        or not 0 < float(bandwidth) < math.inf
    ):
        raise ArgumentError(f"Expected a positive `variance_bandwidth`, got {bandwidth!r}.")
    return float(bandwidth)


def _check_independent_prior(prior) -> tuple[float, float]:
    if not isinstance(prior, (list, tuple)) or len(prior) != 2:
        raise ArgumentError(f"Expected `independent_prior` as (alpha, beta), got {prior!r}.")
    alpha, beta = (_checks.real(v, "independent_prior", lo=0.0) for v in prior)
    if not min(alpha, beta) > 0:
        raise ArgumentError(f"Expected a positive `independent_prior`, got {(alpha, beta)!r}.")
    return alpha, beta


def _check_instance(value, name: str, kind: type) -> None:
    if value is not None and not isinstance(value, kind):
        raise ArgumentTypeError(
            f"Expected `{name}` to be a {kind.__name__} or None, got {type(value).__name__}."
        )


def make_model(
    config: SelectorConfig,
    distances: torch.Tensor,
    *,
    num_ope_sources: int = 0,
    support: torch.Tensor | None = None,
    kernel: Kernel | None = None,
) -> PolicyModel:
    """The (unfitted) model of `config` over the policies at `distances`.

    Args:
        config: the settings (`model`, `kernel`, `noise`, `priors`, `ope_trust`, ...).
        distances: `(K, K)` policy distances (a checked distance matrix).
        num_ope_sources: OPE estimates per policy (0: no OPE).
        support: `(K,)` distances of the policies from the data's support,
            needed by the `"support"` kinds of `config.ope_trust`.
        kernel: the GPyTorch kernel of a config with `kernel="custom"` (copied;
            refused otherwise).

    Examples:
        >>> import torch
        >>> d = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
        >>> type(make_model(SelectorConfig(model="independent"), d)).__name__
        'IndependentModel'
    """
    from .models.gp import PolicyGP
    from .models.independent import IndependentModel
    from .models.trust import OPETrust

    if config.model == "independent":
        alpha, beta = config.independent_prior
        return IndependentModel(alpha=alpha, beta=beta)
    if (config.kernel == CUSTOM_KERNEL) != (kernel is not None):
        raise ArgumentError(
            "Expected a GPyTorch `kernel` exactly when config.kernel is 'custom', got "
            f"config.kernel={config.kernel!r} and kernel={type(kernel).__name__}."
        )
    trust = None
    if config.ope_trust != "shared":
        trust = OPETrust(config.ope_trust, support=support, priors=config.trust_priors)
    return PolicyGP(
        distances,
        kernel=config.kernel if kernel is None else copy.deepcopy(kernel),
        num_ope_sources=num_ope_sources,
        noise=config.noise,
        variance_bandwidth=config.variance_bandwidth,
        tie_noise=config.tie_noise,
        priors=config.priors,
        mean=config.prior_mean,
        trust=trust,
        fit_policies=config.fit_policies,
    )


def make_acquisition(config: SelectorConfig, generator: torch.Generator) -> Acquisition:
    """`config.acquisition` bound to its parameters of `config` and to `generator`.

    Examples:
        >>> import torch
        >>> make_acquisition(SelectorConfig(sqrt_beta=2.0), torch.Generator())
        UCB(sqrt_beta=2.0)
    """
    from .acquisition import build_acquisition

    return build_acquisition(
        config.acquisition, sqrt_beta=config.sqrt_beta, epsilon=config.epsilon, generator=generator
    )
