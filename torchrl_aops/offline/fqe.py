"""Fitted Q Evaluation (FQE) of many fixed policies at once on TorchRL transitions.

FQE estimates the value of a policy `pi` from offline transitions
`(s, a, r, s', terminated)` by regressing a critic on the policy-evaluation
Bellman target `r + gamma * (1 - terminated) * E_{a' ~ pi(s')} Q_target(s', a')`
(truncated transitions are bootstrapped) and reporting
`E_{s0} E_{a ~ pi(s0)} Q(s0, a)` over the initial states `s0`.

All `K` policies, each with `num_bootstrap` critics, train together as one
stacked MLP (parameters shaped `(K * B, ...)`, one `matmul` per layer) on
shared minibatches. Policies are fixed, so their actions on every next state
and initial state are computed once before training.

Seeding follows common random numbers: the train/held-out split, the
minibatch indices, the bootstrap weights of member `b` and the initial weights
of member `b` depend only on `seed` (and `b`), never on `K` or on a policy's
position, so a policy gets the same estimate alone or in a batch and the
comparison between policies is not blurred by different training noise.
"""

from __future__ import annotations

import numbers
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..errors import ArgumentError, ArgumentTypeError
from ._fqe_config import (
    _SAMPLE_INIT,
    _SAMPLE_NEXT,
    FQEConfig,
    FQEDivergenceWarning,
    FQEResult,
    _check_names,
    _seed,
)
from ._fqe_data import (
    action_index,
    as_transitions,
    find_initial_states,
    infer_action_space,
    policy_actions,
)

__all__ = ["FQE", "FQEConfig", "FQEDivergenceWarning", "FQEResult"]

_FIELDS = frozenset(FQEConfig.field_names())


class FQE:
    """Fitted Q Evaluation of a list of fixed policies, batched over policies.

    Args:
        policies: the `K` policies to evaluate: TorchRL modules
            (`TensorDictModule`, `Actor`, `ProbabilisticActor`, any
            `TensorDictModuleBase`) that read the observation entries and
            write the action under the action key.
        config: the settings, an :class:`FQEConfig` (its fields, defaults and
            checks are FQE's); `None` uses the defaults.
        **overrides: settings that replace those of `config`, by name
            (`FQE(policies, gamma=0.9, num_steps=1000)`); see
            :class:`FQEConfig` for each one.

    Attributes:
        config: the :class:`FQEConfig` in use. Each setting also reads as an
            attribute (`fqe.gamma`); assigning one (`fqe.num_steps = 100`)
            replaces `config` by a checked copy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> n = 64
        >>> data = TensorDict({
        ...     "observation": torch.randn(n, 3), "action": torch.rand(n, 1),
        ...     "is_init": torch.arange(n).unsqueeze(-1) % 16 == 0,
        ...     ("next", "observation"): torch.randn(n, 3),
        ...     ("next", "reward"): torch.ones(n, 1),
        ...     ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        ... }, batch_size=[n])
        >>> policies = [TensorDictModule(torch.nn.Linear(3, 1), ["observation"], ["action"])
        ...             for _ in range(2)]
        >>> fqe = FQE(policies, gamma=0.5, num_steps=300, hidden_sizes=(32,), lr=1e-2)
        >>> result = fqe.fit(data)
        >>> result.value.shape, bool((result.value - 2.0).abs().max() < 0.2)
        (torch.Size([2]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable TensorDict keys (`reward`, `done`, `terminated` live under `"next"`).

        Attributes:
            observation: critic input; `("next", observation)` is the next one.
            action: the dataset's action; the policies must write the same key.
            reward: reward of the transition, read at `("next", reward)`.
            done: read only to suggest a fix when `terminated` is missing.
            terminated: stops bootstrapping (truncation does not).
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
        self, policies: Sequence, config: FQEConfig | None = None, **overrides: Any
    ) -> None:
        if config is not None and not isinstance(config, FQEConfig):
            if isinstance(config, bool) or not isinstance(config, numbers.Real):
                raise ArgumentTypeError(
                    f"Expected `config` to be an FQEConfig or None, got {type(config).__name__}; "
                    "pass settings by name, e.g. FQE(policies, gamma=0.9)."
                )
            if "gamma" in overrides:
                raise ArgumentTypeError("FQE() got multiple values for argument 'gamma'.")
            warnings.warn(
                "FQE(policies, gamma) with `gamma` by position is deprecated and will be removed "
                "in 0.3; pass FQE(policies, gamma=...).",
                DeprecationWarning,
                stacklevel=2,
            )
            config, overrides = None, {"gamma": config, **overrides}
        base = FQEConfig() if config is None else config
        if overrides:
            _check_names(overrides, "FQE()")
        self.config = base.replace(**overrides)
        self.policies = list(policies)
        self._tensor_keys = self._AcceptedKeys()

    # Each setting reads as an attribute, and assigning one replaces `config` by a checked
    # copy (the attributes of FQE before FQEConfig, e.g. `fqe.stochastic = [...]`).
    def __getattr__(self, name: str) -> Any:
        config = self.__dict__.get("config")
        if config is not None and name in _FIELDS:
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _FIELDS:
            self.config = self.config.replace(**{name: value})
        else:
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ keys
    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The TensorDict keys in use (see :meth:`set_keys`)."""
        return self._tensor_keys

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Set TensorDict key names, like `LossModule.set_keys` (None restores the default)."""
        fields = self._AcceptedKeys.__dataclass_fields__
        for key, value in kwargs.items():
            if key not in fields:
                raise ArgumentError(
                    f"{key!r} is not an accepted tensordict key; accepted keys are {list(fields)}."
                )
            setattr(
                self._tensor_keys,
                key,
                getattr(self.default_keys(), key) if value is None else value,
            )

    def add_policy(self, policy) -> int:
        """Append a policy to evaluate; returns its index.

        With `fit(..., init_from=previous_result)`, a policy added after the
        previous fit starts from the critic of the previous last policy.
        """
        self.policies.append(policy)
        return len(self.policies) - 1

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        data,
        *,
        initial_states: TensorDictBase | torch.Tensor | None = None,
        init_from: FQEResult | TensorDictBase | None = None,
        init_index: Sequence[int | None] | None = None,
    ) -> FQEResult:
        """Train the critics of all policies and estimate their values.

        Args:
            data: a TorchRL `ReplayBuffer` (all its transitions are used, with
                its transforms) or a TensorDict of transitions whose batch
                dimensions are the transitions.
            initial_states: TensorDict (or `(S, obs_dim)` tensor) of the states
                to average the value over; by default the data's episode
                starts (`is_init`, `step_count == 0` or
                `("collector", "step_count") == 0`).
            init_from: warm start: a previous `FQEResult` (or its
                `state_dict()`); its normalisation is reused and critics are
                copied as `init_index` says.
            init_index: for each policy, the index of the previous policy whose
                critics it starts from, or None for a fresh start. Default:
                the same index, and the last previous policy for policies
                beyond the previous count. Previous critics with non-finite
                parameters (diverged) are not copied.

        Returns:
            An :class:`FQEResult` with `(K,)` `value`, `stderr`, `diverged`.
        """
        from ._fqe_train import BatchedFit

        if len(self.policies) == 0:
            raise ArgumentError("Expected at least one policy in `policies`, got an empty list.")
        cfg, keys = self.config, self._tensor_keys
        trans = as_transitions(data, keys)
        kind, n_act = infer_action_space(
            trans.action, self.policies, keys.action, cfg.action_space, cfg.num_actions
        )
        init_td, _ = find_initial_states(trans, keys, initial_states)
        acts_next, acts_init = self._policy_actions(trans, init_td, kind, n_act)
        data_act = (
            trans.action.reshape(trans.action.shape[0], -1).float()
            if kind == "continuous"
            else action_index(trans.action, kind, n_act, "the dataset")
        )
        init_obs = init_td.get(keys.observation).reshape(init_td.shape[0], -1).float()
        if init_obs.shape[1] != trans.obs.shape[1]:
            raise ArgumentError(
                f"Expected initial-state observations with {trans.obs.shape[1]} features, got "
                f"shape {tuple(init_obs.shape)}."
            )
        fit = BatchedFit(
            cfg,
            trans,
            data_act,
            kind,
            n_act,
            acts_next,
            acts_init,
            init_obs,
            init_from=init_from,
            init_index=init_index,
            progress=sys.stderr.isatty() if cfg.progress is None else cfg.progress,
        )
        return fit.run()

    def _policy_actions(self, trans, init_td, kind, n_act) -> tuple[list, list]:
        """Each policy's actions on every next state and initial state, computed once."""
        stochastic = self._stochastic_flags()
        next_td, key, seed = trans.td.get("next"), self._tensor_keys.action, self.config.seed
        acts_next, acts_init = [], []
        for k, policy in enumerate(self.policies):
            common = dict(
                key=key,
                kind=kind,
                num_actions=n_act,
                data_action_shape=trans.action.shape[1:],
                stochastic=stochastic[k],
                num_samples=self.config.num_action_samples,
            )
            acts_next.append(
                policy_actions(policy, k, next_td, seed=_seed(seed, _SAMPLE_NEXT), **common)
            )
            acts_init.append(
                policy_actions(policy, k, init_td, seed=_seed(seed, _SAMPLE_INIT), **common)
            )
        return acts_next, acts_init

    def _stochastic_flags(self) -> list[bool]:
        k, stochastic = len(self.policies), self.config.stochastic
        if isinstance(stochastic, bool):
            return [stochastic] * k
        if len(stochastic) != k:
            raise ArgumentError(
                f"Expected `stochastic` to be a bool or {k} bools (one per policy), got "
                f"{list(stochastic)!r}."
            )
        return list(stochastic)
