"""Settings and result types of the model-based estimate (private helper of :mod:`.model_based`).

:class:`ModelBasedConfig` is everything the training (:mod:`._model_train`) and
the rollouts (:mod:`._model_rollout`) read; `model_based.py` and both helpers
import from here and not from each other.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import torch
from tensordict import TensorDictBase

from ..errors import ArgumentError, ModelMismatchError

__all__ = ["ModelBasedConfig", "ModelBasedResult", "ModelRolloutWarning"]

_ACTION_SPACES = ("auto", "continuous", "categorical", "one-hot")
# Settings that do not change the estimate: left out of `cache_dict`.
_NOT_IN_CACHE = ("device", "progress", "rollout_chunk")
CACHE_VERSION = 1  # bump when the same settings would give another estimate


@dataclass(frozen=True)
class ModelBasedConfig:
    """Settings of :class:`~torchrl_aops.offline.model_based.ModelBasedOPE`, written once.

    Attributes:
        gamma: discount factor in `[0, 1)`.
        num_members: models in the ensemble, `E` (2 or more: the stderr and
            the disagreement are their spread).
        hidden_sizes: hidden layer widths of every member's MLP.
        num_steps: gradient steps of the ensemble's training (all members
            together, one minibatch each per step).
        batch_size: transitions per member per step.
        lr: Adam learning rate.
        weight_decay: L2 penalty on the members' weights (Adam's).
        holdout_fraction: transitions held out to pick each member's best
            parameters (lowest held-out error, checked every `eval_every`
            steps) and to measure the disagreement on the data; 0: the last
            parameters, and no data reference of the disagreement.
        eval_every: steps between held-out checks.
        horizon: rollout length in steps; None: the shortest `H` with
            `gamma ** H <= horizon_tol` (459 at `gamma = 0.99`, tol 0.01), at
            most `max_horizon`. Rewards beyond `H` are dropped (truncation; no
            learned terminal value, see the module's docstring).
        horizon_tol: the discounted weight left beyond the horizon.
        max_horizon: the longest horizon `horizon=None` may resolve to.
        num_initial_states: most initial states rolled out from (a seeded
            subset of the data's episode starts when there are more); None: all.
        sample_dynamics: draw every next state and reward from the members'
            Gaussian heads (the data's noise is rolled out); False: propagate
            their means (a deterministic model).
        obs_margin: the rolled-out observations are kept within the data's
            range per feature, widened by this fraction of its width on each
            side (the model is not trusted to extrapolate further).
        disagreement_every: measure the disagreement every this many steps
            (from step 0): it evaluates all `E` members at every rollout's
            states, `E` times the cost of a step that only advances each
            rollout with its own member.
        stochastic: evaluate each policy as stochastic (actions drawn under
            RANDOM exploration, one draw per state and step) or deterministic
            (DETERMINISTIC actions); one bool for all or one per policy.
        action_space: `"continuous"`, `"categorical"`, `"one-hot"` or `"auto"`
            (as :class:`~torchrl_aops.offline.fqe.FQE` reads it).
        num_actions: number of discrete actions when it cannot be read.
        seed: seed of every random stream (split, minibatches, bootstraps,
            initialisation, initial-state subset, model noise, action draws).
            The streams do not depend on the policies, so a policy gets the
            same estimate alone or among others.
        device: where the ensemble trains and rolls out (default: the data's).
        rollout_chunk: most model inputs (`E * E * S` per candidate) per
            rollout call; candidates beyond it are rolled out in turn (the
            estimates do not depend on it).
        progress: show a progress bar (rich, on stderr); None: when stderr is
            a terminal.

    Examples:
        >>> cfg = ModelBasedConfig(gamma=0.9, num_members=3)
        >>> cfg.resolved_horizon()  # 0.9 ** 44 <= 0.01
        44
        >>> cfg.cache_dict()["num_members"]
        3
    """

    gamma: float = 0.99
    num_members: int = 5
    hidden_sizes: tuple[int, ...] = (128, 128)
    num_steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-5
    holdout_fraction: float = 0.1
    eval_every: int = 250
    horizon: int | None = None
    horizon_tol: float = 0.01
    max_horizon: int = 1000
    num_initial_states: int | None = 256
    sample_dynamics: bool = True
    obs_margin: float = 0.1
    disagreement_every: int = 10
    stochastic: bool | tuple[bool, ...] = False
    action_space: Literal["auto", "continuous", "categorical", "one-hot"] = "auto"
    num_actions: int | None = None
    seed: int = 0
    device: str | None = None
    rollout_chunk: int = 1 << 17
    progress: bool | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.gamma, (int, float)) or not 0.0 <= self.gamma < 1.0:
            raise ArgumentError(f"Expected `gamma` in [0, 1), got {self.gamma!r}.")
        for name, lo in (
            ("num_members", 2),
            ("num_steps", 1),
            ("batch_size", 1),
            ("eval_every", 1),
            ("max_horizon", 1),
            ("rollout_chunk", 1),
            ("disagreement_every", 1),
        ):
            _check_int(name, getattr(self, name), lo)
        for name in ("horizon", "num_initial_states", "num_actions"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name), 1, none_ok=True)
        hidden = self.hidden_sizes
        if not isinstance(hidden, (tuple, list)) or not all(
            isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden
        ):
            raise ArgumentError(
                f"Expected `hidden_sizes` to be a tuple of integers >= 1, got {hidden!r}."
            )
        object.__setattr__(self, "hidden_sizes", tuple(hidden))
        for name, low, high in (
            ("lr", 0.0, math.inf),
            ("horizon_tol", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not low < v < high:
                raise ArgumentError(f"Expected `{name}` in ({low}, {high}), got {v!r}.")
        for name in ("weight_decay", "obs_margin"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not 0.0 <= v < math.inf:
                raise ArgumentError(f"Expected `{name}` to be a finite number >= 0, got {v!r}.")
        if not isinstance(self.holdout_fraction, (int, float)) or not (
            0.0 <= self.holdout_fraction < 1.0
        ):
            raise ArgumentError(
                f"Expected `holdout_fraction` in [0, 1), got {self.holdout_fraction!r}."
            )
        if self.action_space not in _ACTION_SPACES:
            raise ArgumentError(
                f"Expected `action_space` in {_ACTION_SPACES}, got {self.action_space!r}."
            )
        st = self.stochastic
        if isinstance(st, list):
            object.__setattr__(self, "stochastic", tuple(st))
            st = self.stochastic
        if not isinstance(st, bool) and not (
            isinstance(st, tuple) and all(isinstance(s, bool) for s in st)
        ):
            raise ArgumentError(
                f"Expected `stochastic` to be a bool or a tuple of bools (one per policy), got "
                f"{st!r}."
            )
        for name in ("sample_dynamics",):
            if not isinstance(getattr(self, name), bool):
                raise ArgumentError(f"Expected `{name}` to be a bool, got {getattr(self, name)!r}.")
        if self.progress is not None and not isinstance(self.progress, bool):
            raise ArgumentError(f"Expected `progress` to be None or a bool, got {self.progress!r}.")
        if self.device is not None:
            object.__setattr__(self, "device", str(torch.device(self.device)))

    def resolved_horizon(self) -> int:
        """The rollout length: `horizon`, or the steps the discount needs (see `horizon`)."""
        if self.horizon is not None:
            return int(self.horizon)
        if self.gamma == 0.0:
            return 1
        return min(self.max_horizon, math.ceil(math.log(self.horizon_tol) / math.log(self.gamma)))

    def stochastic_flags(self, k: int) -> list[bool]:
        """One `stochastic` flag per policy, for `k` policies."""
        if isinstance(self.stochastic, bool):
            return [self.stochastic] * k
        if len(self.stochastic) != k:
            raise ArgumentError(
                f"Expected `stochastic` to be a bool or {k} bools (one per policy), got "
                f"{len(self.stochastic)}: {self.stochastic!r}."
            )
        return list(self.stochastic)

    def cache_dict(self) -> dict[str, Any]:
        """The settings that change the estimate, as a JSON-able dict (a cache key's part).

        Leaves out `device`, `progress` and `rollout_chunk`; adds the
        estimator's name and a format version. Combine it with a content hash
        of the data and one of each policy's weights: the model is trained on
        the data alone, and every random stream is independent of the
        policies, so an estimate can be cached per candidate.
        """
        d = {k: v for k, v in asdict(self).items() if k not in _NOT_IN_CACHE}
        d["hidden_sizes"] = list(self.hidden_sizes)
        if isinstance(self.stochastic, tuple):
            d["stochastic"] = list(self.stochastic)
        return {"estimator": "model_based", "version": CACHE_VERSION, **d}


def _check_int(name: str, v: Any, lo: int, none_ok: bool = False) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        extra = "None or " if none_ok else ""
        raise ArgumentError(f"Expected `{name}` to be {extra}an integer >= {lo}, got {v!r}.")


class ModelRolloutWarning(RuntimeWarning):
    """Some policies' model rollouts were not finite; their `value` is nan (see `messages`)."""


class EnsembleMismatchError(ModelMismatchError):
    """`ModelBasedOPE.fit(ensemble=...)` got no trained ensemble of these settings and data
    shapes (a `ValueError`, so a caller may treat it as any refused input)."""


@dataclass
class ModelBasedResult:
    """Value estimates of `K` policies from :meth:`ModelBasedOPE.fit`.

    Attributes:
        value: `(K,)` estimated expected discounted return from the initial
            states over `horizon` steps, the mean over the ensemble's members;
            nan where a rollout was not finite.
        stderr: `(K,)` standard deviation over the `E` members of their value
            estimates (`E - 1` in the denominator): each member is trained
            on its own bootstrap of the data from its own initialisation and
            rolls the policy out on its own. It measures the model's
            uncertainty where the policy goes, not the bias all members share.
        diverged: `(K,)` bool, True where the rollout produced nan/inf (the
            policy's actions or the model's predictions).
        messages: `K` human-readable lines, one per policy.
        member_values: `(K, E)` value estimate of every member.
        disagreement: `(K,)` the members' disagreement along the policy's own
            rollouts: at every step, the standard deviation across all `E`
            members of their predicted next state and reward (normalised
            units, mean over features) at the states the policy reaches,
            averaged with the discount (and survival) weights over steps,
            initial states and members' rollouts. It grows as the policy
            leaves the data; pass it as `ope_support=` of the selector. nan
            where diverged.
        data_disagreement: the same spread on the held-out transitions of
            the data, the level a policy that stays on the data shows (nan
            without a held-out set).
        model_error: `(E,)` root-mean-square held-out error of each member's
            mean prediction (normalised units; nan without a held-out set).
        horizon: rollout steps.
        num_initial_states: initial states every policy was rolled out from.
        model: TensorDict of the ensemble's parameters and normalisation.
    """

    value: torch.Tensor
    stderr: torch.Tensor
    diverged: torch.Tensor
    messages: list[str]
    member_values: torch.Tensor
    disagreement: torch.Tensor
    data_disagreement: float
    model_error: torch.Tensor
    horizon: int
    num_initial_states: int
    model: TensorDictBase = field(repr=False)
