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

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ._fqe_config import (
    _SAMPLE_INIT,
    _SAMPLE_NEXT,
    FQEConfig,
    FQEDivergenceWarning,
    FQEResult,
    _seed,
)
from ._fqe_data import (
    ActionSpace,
    action_index,
    as_transitions,
    find_initial_states,
    infer_action_space,
    policy_actions,
)

__all__ = ["FQE", "FQEDivergenceWarning", "FQEResult"]


class FQE:
    """Fitted Q Evaluation of a list of fixed policies, batched over policies.

    Args:
        policies: the `K` policies to evaluate: TorchRL modules
            (`TensorDictModule`, `Actor`, `ProbabilisticActor`, any
            `TensorDictModuleBase`) that read the observation entries and
            write the action under the action key.
        gamma: discount factor in `[0, 1)`.
        num_steps: gradient steps (upper bound when early stopping).
        batch_size: transitions per minibatch, shared by all critics.
        lr: Adam learning rate.
        hidden_sizes: hidden layer widths of every critic MLP.
        tau: Polyak factor of the soft target update
            (`target <- (1 - tau) target + tau online`). Values propagate
            over the `1 / (1 - gamma)` horizon in about `1 / (tau (1 - gamma))`
            steps per e-fold: with 0.05 (and 3000 steps) CartPole-v1 values
            stayed near their initial upper bound `max(r) / (1 - gamma)` and
            the zoo's top pick was wrong; 0.2 with 6000 steps and (128, 128)
            critics met Spearman >= 0.8 and regret@1 0 on both cartpole zoos
            (`benchmarks/offline_quality.py`, FQE seeds 0 and 1).
        target_update: `"soft"` (every step, `tau`) or `"hard"` (copy every
            `hard_update_period` steps).
        hard_update_period: steps between hard target copies.
        loss: `"huber"` or `"l2"` on the TD error (rewards are normalised so
            that values lie in about `[-1, 1]`; `huber_delta` is on that scale).
        huber_delta: Huber threshold on the normalised TD error.
        num_bootstrap: critics per policy, `B`; 1 disables the ensemble.
        bootstrap_weights: per-transition weights of each member, drawn once:
            `"poisson"` (Poisson(1), a resample of the data) or `"exponential"`
            (Bayesian bootstrap).
        stochastic: whether to evaluate each policy as stochastic (its actions
            drawn under RANDOM exploration) or deterministic (its
            DETERMINISTIC action, like `torchrl.collectors.Evaluator`'s
            default); one bool for all or one per policy. Evaluate a policy
            the way it will be deployed.
        num_action_samples: draws of next actions per state for stochastic
            policies whose probabilities cannot be read (all continuous ones);
            their Q-values are averaged. Discrete policies exposing
            `probs`/`logits` (e.g. a `ProbabilisticActor` with a
            `Categorical`/`OneHotCategorical`) use the exact expectation.
        action_space: `"continuous"`, `"categorical"` (integer indices),
            `"one-hot"`, or `"auto"` (from the policies' `spec`, else the
            dataset's action dtype).
        num_actions: number of discrete actions when it cannot be read from a
            spec or the one-hot width.
        holdout_fraction: fraction of transitions held out for the TD-error
            early-stopping criterion and divergence checks.
        early_stopping: stop a policy's training when its value estimate
            (mean over members of the initial-state value) has converged: it
            moved by at most `early_stopping_tol` times the width of the value
            range (`(max(r) - min(r)) / (1 - gamma)`) over the last `patience`
            evaluations, and at least `min_steps` steps have run. (A held-out
            TD-error plateau is reached long before values have propagated
            over the `1 / (1 - gamma)` horizon, so it is not used.)
        eval_every: steps between held-out evaluations.
        patience: evaluations without improvement before stopping.
        early_stopping_tol: largest change of the value, relative to the value
            range's width, that counts as converged.
        min_steps: no early stopping before this many steps; None ties it to
            the time the target network needs to propagate values over the
            effective horizon: `1 / (tau * (1 - gamma))` steps for soft
            updates, `hard_update_period / (1 - gamma)` for hard ones (at most
            `num_steps`).
        divergence_slack: a value is flagged as diverged when outside the
            range the rewards allow (`[min(r), max(r)] / (1 - gamma)`, widened
            to include 0 when the data has terminations) by more than this
            fraction of the range's width.
        lstd_every: every this many steps (and once at the end), replace each
            critic's last linear layer by its least-squares TD fixed point
            given the critic's learned features (LSTD-Q on the last hidden
            layer, as in "shallow updates" of Levine et al., 2017). This does
            all Bellman backups of the head at once, so values reach the full
            `1 / (1 - gamma)` horizon in a few thousand steps where soft
            target updates alone need about `1 / (tau * (1 - gamma))` steps
            per e-fold. 0 (the default) turns it off (plain FQE): on the
            cartpole zoos the off-policy solve extrapolated to initial-state
            values outside `[0, max(r) / (1 - gamma)]` and lowered the rank
            correlation (swingup 0.88 -> 0.57 with it every 500 steps). A
            critic whose solution is not finite or leaves the value range on
            the data keeps its head.
        lstd_samples: training transitions used by each least-squares solve.
        lstd_ridge: ridge regularisation of the solve, relative to the mean
            squared feature.
        normalize_observations: standardise observations (and continuous
            actions) with the dataset's mean and std.
        normalize_rewards: scale rewards by `(1 - gamma) / max|r|` so that
            values lie in `[-1, 1]`.
        critics_per_block: critics per forward/backward block within a step
            (all blocks share the minibatch; one optimizer step per step).
            Blocks of ~20 keep activations in CPU cache (measured 1.2-1.35x
            faster than one block of 60 width-128 critics, and than blocks of
            10, on one thread); None uses one block. Results
            depend on it only through float rounding (~1e-6 relative).
        seed: seed of every random stream (split, minibatches, bootstrap
            weights, critic initialisation, action sampling).
        device: where the critics train (default: the data's device).
        progress: show a progress bar; `None` shows one when stderr is a
            terminal.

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
        self,
        policies: Sequence,
        gamma: float = 0.99,
        *,
        num_steps: int = 6000,
        batch_size: int = 256,
        lr: float = 1e-3,
        hidden_sizes: Sequence[int] = (128, 128),
        tau: float = 0.2,
        target_update: Literal["soft", "hard"] = "soft",
        hard_update_period: int = 200,
        loss: Literal["huber", "l2"] = "huber",
        huber_delta: float = 1.0,
        num_bootstrap: int = 3,
        bootstrap_weights: Literal["poisson", "exponential"] = "poisson",
        stochastic: bool | Sequence[bool] = False,
        num_action_samples: int = 4,
        action_space: ActionSpace = "auto",
        num_actions: int | None = None,
        holdout_fraction: float = 0.05,
        early_stopping: bool = True,
        eval_every: int = 100,
        patience: int = 5,
        early_stopping_tol: float = 5e-3,
        min_steps: int | None = None,
        divergence_slack: float = 0.25,
        lstd_every: int = 0,
        lstd_samples: int = 4096,
        lstd_ridge: float = 1e-3,
        normalize_observations: bool = True,
        normalize_rewards: bool = True,
        critics_per_block: int | None = 20,
        seed: int = 0,
        device: torch.device | str | None = None,
        progress: bool | None = None,
    ) -> None:
        self.policies = list(policies)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"Expected `gamma` in [0, 1), got {gamma}.")
        for name, v, lo in (
            ("num_steps", num_steps, 1),
            ("batch_size", batch_size, 1),
            ("num_bootstrap", num_bootstrap, 1),
            ("num_action_samples", num_action_samples, 1),
            ("eval_every", eval_every, 1),
            ("patience", patience, 1),
            ("hard_update_period", hard_update_period, 1),
        ):
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"Expected `{name}` to be an integer >= {lo}, got {v!r}.")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"Expected `tau` in (0, 1], got {tau}.")
        if not 0.0 <= holdout_fraction < 1.0:
            raise ValueError(f"Expected `holdout_fraction` in [0, 1), got {holdout_fraction}.")
        for name, v, options in (
            ("target_update", target_update, ("soft", "hard")),
            ("loss", loss, ("huber", "l2")),
            ("bootstrap_weights", bootstrap_weights, ("poisson", "exponential")),
        ):
            if v not in options:
                raise ValueError(f"Expected `{name}` in {options}, got {v!r}.")
        self.gamma = float(gamma)
        self.num_steps, self.batch_size, self.lr = num_steps, batch_size, float(lr)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.tau, self.target_update = tau, target_update
        self.hard_update_period = hard_update_period
        self.loss, self.huber_delta = loss, float(huber_delta)
        self.num_bootstrap, self.bootstrap_weights = num_bootstrap, bootstrap_weights
        self.stochastic = stochastic
        self.num_action_samples = num_action_samples
        self.action_space, self.num_actions = action_space, num_actions
        self.holdout_fraction, self.early_stopping = holdout_fraction, early_stopping
        self.eval_every, self.patience = eval_every, patience
        self.early_stopping_tol, self.min_steps = early_stopping_tol, min_steps
        self.divergence_slack = divergence_slack
        if not isinstance(lstd_every, int) or lstd_every < 0:
            raise ValueError(f"Expected `lstd_every` to be an integer >= 0, got {lstd_every!r}.")
        self.lstd_every, self.lstd_samples, self.lstd_ridge = lstd_every, lstd_samples, lstd_ridge
        self.normalize_observations = normalize_observations
        self.normalize_rewards = normalize_rewards
        if critics_per_block is not None and (
            not isinstance(critics_per_block, int) or critics_per_block < 1
        ):
            raise ValueError(
                f"Expected `critics_per_block` to be None or an integer >= 1, got "
                f"{critics_per_block!r}."
            )
        self.critics_per_block = critics_per_block
        self.seed = int(seed)
        self.device = None if device is None else torch.device(device)
        self.progress = progress
        self._tensor_keys = self._AcceptedKeys()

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
                raise ValueError(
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
        from ._fqe_train import fit_batched

        if len(self.policies) == 0:
            raise ValueError("Expected at least one policy in `policies`, got an empty list.")
        keys = self._tensor_keys
        trans = as_transitions(data, keys)
        kind, n_act = infer_action_space(
            trans.action, self.policies, keys.action, self.action_space, self.num_actions
        )
        init_td, _ = find_initial_states(trans, keys, initial_states)
        stochastic = self._stochastic_flags()
        next_td = trans.td.get("next")
        acts_next, acts_init = [], []
        for k, policy in enumerate(self.policies):
            common = dict(
                key=keys.action,
                kind=kind,
                num_actions=n_act,
                data_action_shape=trans.action.shape[1:],
                stochastic=stochastic[k],
                num_samples=self.num_action_samples,
            )
            acts_next.append(
                policy_actions(policy, k, next_td, seed=_seed(self.seed, _SAMPLE_NEXT), **common)
            )
            acts_init.append(
                policy_actions(policy, k, init_td, seed=_seed(self.seed, _SAMPLE_INIT), **common)
            )
        data_act = (
            trans.action.reshape(trans.action.shape[0], -1).float()
            if kind == "continuous"
            else action_index(trans.action, kind, n_act, "the dataset")
        )
        init_obs = init_td.get(keys.observation).reshape(init_td.shape[0], -1).float()
        if init_obs.shape[1] != trans.obs.shape[1]:
            raise ValueError(
                f"Expected initial-state observations with {trans.obs.shape[1]} features, got "
                f"shape {tuple(init_obs.shape)}."
            )
        return fit_batched(
            self.config(),
            trans,
            data_act,
            kind,
            n_act,
            acts_next,
            acts_init,
            init_obs,
            init_from=init_from,
            init_index=init_index,
        )

    def _stochastic_flags(self) -> list[bool]:
        k = len(self.policies)
        if isinstance(self.stochastic, bool):
            return [self.stochastic] * k
        flags = list(self.stochastic)
        if len(flags) != k or not all(isinstance(f, bool) for f in flags):
            raise ValueError(
                f"Expected `stochastic` to be a bool or {k} bools (one per policy), got "
                f"{self.stochastic!r}."
            )
        return flags

    def config(self) -> FQEConfig:
        """The training settings as one frozen :class:`FQEConfig` (what the batched fit reads)."""
        if self.min_steps is not None:
            min_steps = int(self.min_steps)
        else:
            per_backup = 1.0 / self.tau if self.target_update == "soft" else self.hard_update_period
            min_steps = min(self.num_steps, int(round(per_backup / (1.0 - self.gamma))))
        return FQEConfig(
            gamma=self.gamma,
            num_steps=self.num_steps,
            batch_size=self.batch_size,
            lr=self.lr,
            hidden_sizes=self.hidden_sizes,
            tau=self.tau,
            target_update=self.target_update,
            hard_update_period=self.hard_update_period,
            loss=self.loss,
            huber_delta=self.huber_delta,
            num_bootstrap=self.num_bootstrap,
            bootstrap_weights=self.bootstrap_weights,
            holdout_fraction=self.holdout_fraction,
            early_stopping=self.early_stopping,
            eval_every=self.eval_every,
            patience=self.patience,
            early_stopping_tol=self.early_stopping_tol,
            min_steps=min_steps,
            divergence_slack=self.divergence_slack,
            lstd_every=self.lstd_every,
            lstd_samples=self.lstd_samples,
            lstd_ridge=self.lstd_ridge,
            normalize_observations=self.normalize_observations,
            normalize_rewards=self.normalize_rewards,
            critics_per_block=self.critics_per_block,
            seed=self.seed,
            device=self.device,
            progress=sys.stderr.isatty() if self.progress is None else bool(self.progress),
        )
