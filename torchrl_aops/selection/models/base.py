"""`PolicyModel`: what :class:`~torchrl_aops.ActivePolicySelector` needs of a model."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import torch

from ..observations import PolicyObservations
from ..posterior import PolicyPosterior

__all__ = ["PolicyModel"]


@runtime_checkable
class PolicyModel(Protocol):
    """A model of the K policy values: observations in, a posterior out.

    Implemented by :class:`~torchrl_aops.selection.models.gp.PolicyGP` and
    :class:`~torchrl_aops.selection.models.independent.IndependentModel`; the
    selector calls nothing else, so a new model only has to provide these.

    Examples:
        >>> from torchrl_aops.selection.models.independent import IndependentModel
        >>> isinstance(IndependentModel(), PolicyModel)
        True
    """

    def fit(
        self, obs: PolicyObservations, *, max_iter: int = 100, warm_start: bool = True
    ) -> float:
        """Fit the hyper-parameters to everything observed; returns the objective (or nan).

        `warm_start=False` starts from the model's initial values (the first fit).
        """
        ...

    def posterior(self, obs: PolicyObservations) -> PolicyPosterior:
        """The joint posterior of the K policy values, in the observations' units."""
        ...

    def set_distances(self, distances: torch.Tensor) -> None:
        """New `(K', K')` policy distances (a policy was added).

        Raises `ValueError`, changing nothing, if the model cannot take them.
        """
        ...

    def hyperparameters(self) -> dict[str, Any]:
        """Current hyper-parameters (for logs and reports)."""
        ...

    def state_dict(self) -> Mapping[str, torch.Tensor]:
        """The fitted state as tensors."""
        ...

    def load_state_dict(self, state_dict: Mapping[str, torch.Tensor]) -> Any:
        """Restore :meth:`state_dict` (raises on a mismatched state)."""
        ...
