""":class:`TrustPriors` (public home :mod:`torchrl_aops.selection.models.trust`), without torch,
so that a :class:`~torchrl_aops.selection.config.SelectorConfig` is made without it."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrustPriors:
    """Priors of the trust parameters.

    Attributes:
        support_growth: (median, log-space standard deviation) of the
            log-normal prior of the growth `tau` (per unit of the normalised
            feature). At the median 1, a policy at the mean feature gets twice
            the OPE noise of one on the data.
        outlier_shape: shape `a` of each multiplier's `IG(a, a + 1)` prior
            (mode 1); smaller is heavier-tailed (1: a Student-t with about 2
            degrees of freedom).
    """

    support_growth: tuple[float, float] = (1.0, 1.5)
    outlier_shape: float = 1.0
