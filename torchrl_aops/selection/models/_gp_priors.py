"""The hyper-parameter priors of :class:`~torchrl_aops.selection.models.gp.PolicyGP`.

:class:`GPPriors` (imported from :mod:`torchrl_aops.selection.models.gp`, its public home)
gives each prior by its mode and shape; the objective reads them as the `(alpha, beta)`
of an inverse gamma.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ...errors import ArgumentError, ArgumentTypeError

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
        fields: dict[str, Any] = {
            k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in state.items()
        }
        return cls(**fields)


def inverse_gamma_parameters(mode_alpha: tuple[float, float]) -> tuple[float, float]:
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
