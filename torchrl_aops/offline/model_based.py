"""A model-based off-policy estimate of many fixed policies: a learned model, rolled out.

A second opinion beside :mod:`~torchrl_aops.offline.fqe`, with errors of another
kind (the OPE benchmark DOPE, Fu et al. 2021, found model-based estimates rank
policies better than FQE on many tasks, and differently wrong): an ensemble of
`E` probabilistic models of the dynamics, reward and termination is trained
once on the transitions, for all candidates (the training reads no policy),
then every candidate is rolled out in each member from the data's initial
states, all `K` candidates through the ensemble together, and its value is the
discounted return of those rollouts.

- **Horizon: truncation**, at the `H` steps after which the discount leaves
  less than `horizon_tol` of the weight (459 at `gamma = 0.99`), so the
  dropped tail is at most `horizon_tol * max|r| / (1 - gamma)`. A learned
  terminal value would be a critic per candidate: FQE's cost and FQE's
  extrapolation error again, tying the two sources' errors together where the
  point of this one is to err differently; a rollout of the stacked ensemble
  costs seconds.
- **Uncertainty**: `stderr` is the spread of the `E` members' values (each
  trained on its own bootstrap of the data), and `disagreement` is the
  members' spread of predictions at the states each candidate's own rollout
  reaches: small where the data covers them, large where the policy leaves it
  (the signal MOPO and MOReL penalise). It is a per-candidate feature for
  `ActivePolicySelector(..., ope_trust="support", ope_support=...)`.
- Termination is a learned probability, carried as a survival weight (no
  sampling); next states and rewards are drawn from the members' Gaussian
  heads (`sample_dynamics=False`: their means); states stay within the data's
  range (widened by `obs_margin`), rewards within the data's.
- Deterministic policies run under DETERMINISTIC exploration, stochastic ones
  under RANDOM (one draw per state and step); discrete actions (indices or
  one-hot) enter the model one-hot, continuous ones standardised.

A candidate whose rollout is not finite (its actions, or the model's
predictions) gets a nan value, a message saying where, and a
:class:`ModelRolloutWarning`; the others are unaffected.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .._progress import progress_bar
from ..errors import ArgumentError, ArgumentTypeError
from ._fqe_config import _seed
from ._fqe_data import action_index, as_transitions, find_initial_states, infer_action_space
from ._model_config import (
    EnsembleMismatchError,
    ModelBasedConfig,
    ModelBasedResult,
    ModelRolloutWarning,
)
from ._model_rollout import RolloutSpec, rollout_all
from ._model_train import SUBSET, load_ensemble, train_ensemble

__all__ = [
    "EnsembleMismatchError",
    "ModelBasedConfig",
    "ModelBasedOPE",
    "ModelBasedResult",
    "ModelRolloutWarning",
]


class ModelBasedOPE:
    """Model-based off-policy evaluation of a list of fixed policies, batched over policies.

    Args:
        policies: the `K` policies to evaluate: TorchRL modules
            (`TensorDictModule`, `Actor`, `ProbabilisticActor`, any
            `TensorDictModuleBase`) that read the observation entry and write
            the action under the action key.
        config: the settings (:class:`ModelBasedConfig`); None: the defaults.
        **overrides: fields of :class:`ModelBasedConfig` to change, e.g.
            `gamma=0.9, num_members=7`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> g = torch.Generator().manual_seed(0)
        >>> n = 512
        >>> s, a = torch.rand(n, 1, generator=g) * 2 - 1, torch.rand(n, 1, generator=g) * 2 - 1
        >>> data = TensorDict({
        ...     "observation": s, "action": a, "is_init": torch.arange(n)[:, None] % 64 == 0,
        ...     ("next", "observation"): (0.8 * s + 0.2 * a).clamp(-1, 1),
        ...     ("next", "reward"): 1.0 - s.abs(),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ... }, batch_size=[n])
        >>> stay = TensorDictModule(lambda o: -o, ["observation"], ["action"])
        >>> push = TensorDictModule(lambda o: torch.ones_like(o), ["observation"], ["action"])
        >>> ope = ModelBasedOPE([stay, push], gamma=0.8, num_steps=400, hidden_sizes=(32, 32),
        ...                     num_members=3, progress=False)
        >>> result = ope.fit(data)
        >>> result.value.shape, bool(result.value[0] > result.value[1])
        (torch.Size([2]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (`reward`, `done`, `terminated` live under `"next"`).

        Attributes:
            observation: the model's and the policies' input; `("next",
                observation)` is the next one.
            action: the dataset's action; the policies must write the same key.
            reward: reward of the transition, read at `("next", reward)`.
            done: read only to suggest a fix when `terminated` is missing.
            terminated: what the termination model learns (truncation is not
                termination).
            is_init: True at episode starts (torchrl `InitTracker`).
            step_count: 0 at episode starts (torchrl `StepCounter`).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        is_init: NestedKey = "is_init"
        step_count: NestedKey = "step_count"

    default_keys = _AcceptedKeys

    def __init__(
        self, policies: Sequence, config: ModelBasedConfig | None = None, **overrides: Any
    ) -> None:
        if config is None:
            config = ModelBasedConfig()
        if not isinstance(config, ModelBasedConfig):
            raise ArgumentTypeError(
                f"Expected `config` to be a ModelBasedConfig or None, got {type(config).__name__}."
            )
        fields = {f.name for f in dataclasses.fields(ModelBasedConfig)}
        if unknown := sorted(set(overrides) - fields):
            raise ArgumentTypeError(
                f"Unknown setting(s) {unknown} of ModelBasedOPE; the settings are the fields of "
                f"ModelBasedConfig: {sorted(fields)}."
            )
        self.config: ModelBasedConfig = dataclasses.replace(config, **overrides)
        self.policies = list(policies)
        self._tensor_keys = self._AcceptedKeys()

    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The TensorDict keys in use (see :meth:`set_keys`)."""
        return self._tensor_keys

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Set TensorDict key names, like `LossModule.set_keys` (None restores the default)."""
        fields = self._AcceptedKeys.__dataclass_fields__
        for key in kwargs:
            if key not in fields:
                raise ArgumentError(
                    f"{key!r} is not an accepted tensordict key; accepted keys are {list(fields)}."
                )
        for key, value in kwargs.items():
            setattr(
                self._tensor_keys,
                key,
                getattr(self.default_keys(), key) if value is None else value,
            )

    def fit(
        self,
        data,
        *,
        initial_states: TensorDictBase | torch.Tensor | None = None,
        ensemble: TensorDictBase | None = None,
    ) -> ModelBasedResult:
        """Train the ensemble on `data`, roll every policy out in it, estimate the values.

        Args:
            data: a TorchRL `ReplayBuffer` (all its transitions, with its
                transforms) or a TensorDict of transitions whose batch
                dimensions are the transitions.
            initial_states: TensorDict (or `(S, obs_dim)` tensor) of the states
                the rollouts start from; by default the data's episode starts
                (`is_init`, `step_count == 0` or `("collector", "step_count") == 0`).
            ensemble: a trained ensemble (an earlier result's `model`) to roll these
                policies out in instead of training one: the training reads no policy, so
                candidates that come later (a new checkpoint) need only their rollouts.
                Its held-out error and disagreement are measured on `data`'s held-out
                split; it must come from the same settings and data of the same shapes
                (else :class:`EnsembleMismatchError`).

        Returns:
            A :class:`ModelBasedResult` with `(K,)` `value`, `stderr`,
            `diverged` and `disagreement`, and a message per policy.
        """
        cfg, keys = self.config, self._tensor_keys
        k = len(self.policies)
        if k == 0:
            raise ArgumentError("Expected at least one policy in `policies`, got an empty list.")
        flags = cfg.stochastic_flags(k)
        trans = as_transitions(data, keys)
        kind, n_act = infer_action_space(
            trans.action, self.policies, keys.action, cfg.action_space, cfg.num_actions
        )
        data_act = (
            trans.action.reshape(trans.action.shape[0], -1).float()
            if kind == "continuous"
            else action_index(trans.action, kind, n_act, "the dataset")
        )
        init_obs = self._initial_observations(trans, initial_states)
        raw_obs = trans.td.get(keys.observation)
        spec = RolloutSpec(
            obs_key=keys.observation,
            action_key=keys.action,
            obs_shape=raw_obs.shape[1:],
            obs_dtype=raw_obs.dtype if raw_obs.is_floating_point() else torch.float32,
            action_shape=trans.action.shape[1:],
            kind=kind,
            num_actions=n_act,
        )
        horizon = cfg.resolved_horizon()
        show = sys.stderr.isatty() if cfg.progress is None else cfg.progress
        steps = 0 if ensemble is not None else cfg.num_steps
        with progress_bar(show, steps + k * horizon, "model-based OPE") as advance:
            if ensemble is None:
                ens, model_error, data_dis = train_ensemble(
                    cfg, trans, data_act, kind, n_act, advance
                )
            else:
                ens, model_error, data_dis = load_ensemble(
                    cfg, trans, data_act, kind, n_act, ensemble
                )
            roll = rollout_all(
                cfg, ens, self.policies, init_obs.to(ens.obs_loc.device), spec, flags, advance
            )
        return self._result(ens, roll, model_error, data_dis, horizon, init_obs.shape[0])

    def _initial_observations(self, trans, initial_states) -> torch.Tensor:
        keys, cfg = self._tensor_keys, self.config
        init_td, _ = find_initial_states(trans, keys, initial_states)
        init_obs = init_td.get(keys.observation).reshape(init_td.shape[0], -1).float()
        if init_obs.shape[1] != trans.obs.shape[1]:
            raise ArgumentError(
                f"Expected initial-state observations with {trans.obs.shape[1]} features, got "
                f"shape {tuple(init_obs.shape)}."
            )
        if not torch.isfinite(init_obs).all():
            raise ArgumentError(
                "Expected finite initial-state observations, got nan or inf; drop those states."
            )
        s = init_obs.shape[0]
        if cfg.num_initial_states is not None and s > cfg.num_initial_states:
            gen = torch.Generator().manual_seed(_seed(cfg.seed, SUBSET))
            keep = torch.randperm(s, generator=gen)[: cfg.num_initial_states].sort().values
            init_obs = init_obs[keep]
        return init_obs

    def _result(self, ens, roll, model_error, data_dis, horizon, s_num) -> ModelBasedResult:
        mv = roll.member_values.double()
        value = mv.mean(1)
        stderr = mv.std(1, unbiased=True)
        diverged = torch.tensor([f is not None for f in roll.failure], dtype=torch.bool)
        messages = []
        for i, why in enumerate(roll.failure):
            if why is not None:
                messages.append(f"model rollout not finite ({why}); no estimate")
                continue
            rel = float(roll.disagreement[i]) / data_dis if data_dis > 0 else math.nan
            messages.append(
                f"value {float(value[i]):.4g} ± {float(stderr[i]):.2g} over {ens.num_members} "
                f"models, {s_num} initial states, {horizon} steps; disagreement "
                f"{float(roll.disagreement[i]):.3g} ({rel:.2f}x the data's)"
            )
        if diverged.any():
            bad = diverged.nonzero().flatten().tolist()
            warnings.warn(
                f"Model-based rollouts of policies {bad} were not finite; their value is nan "
                f"({messages[bad[0]]}).",
                ModelRolloutWarning,
                stacklevel=3,
            )
        return ModelBasedResult(
            value=value,
            stderr=stderr,
            diverged=diverged,
            messages=messages,
            member_values=mv,
            disagreement=roll.disagreement.double(),
            data_disagreement=float(data_dis),
            model_error=model_error,
            horizon=horizon,
            num_initial_states=s_num,
            model=ens.state_dict(),
        )
