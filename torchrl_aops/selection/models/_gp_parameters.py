"""The hyper-parameters of :class:`~torchrl_aops.selection.models.gp.PolicyGP`, and its distances.

The GP's parameters in their constrained values, set and read in standardised units,
its initial values and its trust parameters (:mod:`~torchrl_aops.selection.models.trust`),
and the distance matrix with what derives from it. A part of the model, not a model.
"""

from __future__ import annotations

import math
from typing import Any

import gpytorch
import numpy as np
import torch
from gpytorch.kernels import Kernel

from ...errors import ArgumentError
from ..distances import as_distance_matrix
from ..observations import PolicyObservations
from ._gp_anchor import Anchor
from ._gp_priors import GPPriors
from .kernels import PolicyDistanceKernel, mean_distance, median_distance
from .priors import InverseGammaPrior
from .trust import OPETrust


class GPParameters(gpytorch.Module):
    """The parameter methods of :class:`~torchrl_aops.selection.models.gp.PolicyGP`.

    A part of the model, not a model: :class:`PolicyGP` builds what is declared here.
    """

    # Set by PolicyGP.__init__ (the options, checked there).
    priors: GPPriors
    trust: OPETrust | None
    mean_kind: str
    noise: str
    tie_noise: bool
    learn_ope_noise: bool
    num_ope_sources: int
    jitter: float
    variance_bandwidth: float
    fit_policies: int | None
    kernel_name: str
    covar_module: Any  # gpytorch AdditiveKernel: the kernel plus the bias kernel
    mean_module: Any  # gpytorch ConstantMean
    # Registered buffers.
    policy_distances: torch.Tensor  # `(K, K)`, with a custom kernel
    variance_alpha: torch.Tensor
    trust_theta: torch.Tensor
    fit_units: torch.Tensor
    # Caches and what derives from the distances.
    _initial_kernel: dict[str, Any] | None
    _distance_unit: float
    _median: float
    _mean_distance: float
    _pool_weights: np.ndarray | None
    _anchor: tuple[tuple, Anchor] | None  # the OPE-only posterior, keyed by its inputs
    _subset_order: np.ndarray | None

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
        trust = self.trust
        assert trust is not None, "only a model with `trust` has trust parameters"
        if self.trust_theta.numel() == 0:
            return trust.initial(self.num_policies)
        return trust.resize(self.trust_theta.numpy(), self.num_policies)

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

    def units(self, obs: PolicyObservations) -> tuple[float, float]:
        """`(centre, scale)` of the standardised units: the last fit's, else `obs`'s own."""
        centre, scale = self.fit_units.tolist()
        if math.isnan(centre):
            return obs.location_scale()
        return centre, scale
