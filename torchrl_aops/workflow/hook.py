"""A TorchRL `Trainer` hook that keeps choosing which snapshot of the policy to deploy.

Every `every` calls, :class:`ActivePolicySelectorHook` copies the current
policy, adds it as a candidate of an
:class:`~torchrl_aops.selection.selector.ActivePolicySelector` (its action fingerprint
gives its distances to the earlier snapshots, FQE on the replay buffer its
OPE value, warm-started from the previous snapshot's critic), spends a few
evaluation episodes on the candidates the selector suggests, and logs
`aops/...` scalars. Its state (snapshots, selector, fingerprint states) is
part of the trainer's checkpoint.

With a trainer that has a logger (`Trainer(logger=...)`), every evaluation return is
also logged through it, as `select --logger` logs a run
(:class:`~torchrl_aops.workflow.loggers.SelectionLogger`): the recommended snapshot, its
posterior mean and std, P(best), the expected regret and the returns so far, under
`aops/per_return/...` at step = the number of returns (the trainer's own `aops/...`
scalars are at its frame count).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.trainers import TrainerHookBase

from ..errors import ArgumentError
from ..offline.support import check_transitions, count_transitions
from ..selection.distances import action_distances
from ..selection.posterior import deploy_decision
from ..selection.selector import ActivePolicySelector
from ._hook_estimates import SnapshotEstimates
from .loggers import SelectionLogger, trace_entry
from .loop import episode_seed, run_episodes
from .rollouts import RolloutRunner
from .settings import DeployRule, RunOptions, RunSettings, SettingError, StopRule

__all__ = ["ActivePolicySelectorHook", "Recommendation"]

_STATE_VERSION = 1
PER_RETURN_PREFIX = "aops/per_return"  # the trainer logger's names of the per-return scalars


@dataclass(frozen=True)
class Recommendation:
    """The snapshot to deploy.

    Attributes:
        index: candidate index (snapshot order).
        name: candidate name, `"frames-<collected frames>"`.
        frames: collected frames when the snapshot was taken.
        posterior_mean: posterior mean of its value.
        probability_best: posterior probability that it is the best snapshot.
        policy: the snapshot itself (a deep copy of the policy).
        posterior_std: posterior standard deviation of its value.
        expected_regret: posterior expected regret of deploying it.
    """

    index: int
    name: str
    frames: int
    posterior_mean: float
    probability_best: float
    policy: nn.Module
    posterior_std: float = math.nan
    expected_regret: float = math.nan


def _fqe_state(result: Any) -> dict[str, Any]:
    td = result.state_dict() if hasattr(result, "state_dict") else result
    return {
        "critic": td["critic"].to_dict(),
        "critic_batch": list(td["critic"].batch_size),
        "normalization": td["normalization"].to_dict(),
    }


# RunSettings' names -> the hook's arguments.
_HOOK_NAMES = {
    "env": "env_factory",
    "fqe": "fqe_kwargs",
    "selector": "selector_config",
    "model": "model_kwargs",
}


def _checked_settings(selector_config: Any, **run: Any) -> RunSettings:
    """The hook's settings through the run's own checks (:class:`RunSettings`, and
    :class:`SelectorConfig` for `selector_config`); a `SettingError` names the bad one."""
    from ..selection.config import SelectorConfig

    if selector_config is not None and not isinstance(selector_config, Mapping):
        raise SettingError(
            "selector_config",
            "Expected `selector_config` to be a mapping of SelectorConfig fields or None, got "
            f"{type(selector_config).__name__}.",
        )
    try:
        config = SelectorConfig(**dict(selector_config or {}))
    except (TypeError, ValueError) as err:
        message = f"Expected `selector_config` that ActivePolicySelector takes: {err}"
        raise SettingError("selector_config", message) from None
    try:
        return RunSettings(selector=config, **run)
    except SettingError as err:  # named as the hook's arguments are
        name = _HOOK_NAMES.get(err.field, err.field)
        raise SettingError(name, str(err).replace(f"`{err.field}`", f"`{name}`")) from None


def _check_schedule(every: Any, episodes: Any, dest: Any, background: Any) -> None:
    """The hook's own arguments (when it runs, how many episodes, where), checked."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ArgumentError(f"Expected `every` to be a positive int, got {every!r}.")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 0:
        raise ArgumentError(
            f"Expected `episodes_per_round` to be a non-negative int, got {episodes!r}."
        )
    if dest not in ("post_steps_log", "post_optim"):
        raise ArgumentError(f"Expected `dest` in ('post_steps_log', 'post_optim'), got {dest!r}.")
    if not isinstance(background, bool):
        raise ArgumentError(f"Expected `estimate_in_background` to be a bool, got {background!r}.")


def _default_policy_getter(trainer: Any) -> nn.Module:
    loss = getattr(trainer, "loss_module", None)
    for attr in ("actor_network", "value_network", "policy"):
        module = getattr(loss, attr, None)
        if isinstance(module, nn.Module):
            return module
    raise ArgumentError(
        "Could not find the policy on `trainer.loss_module` (tried actor_network, value_network, "
        "policy); pass `policy_getter=lambda trainer: my_policy` to ActivePolicySelectorHook."
    )


class ActivePolicySelectorHook(SnapshotEstimates, TrainerHookBase):
    """Snapshot the policy during training and select the snapshot to deploy with A-OPS.

    Every setting is checked here, with the run's own checks (`select`'s), not at the
    first snapshot: a bad value raises a `ValueError` naming it before training starts.
    The run's settings default to :class:`RunSettings`' and :class:`RunOptions`' fields.

    Args:
        selector_config: fields of :class:`~torchrl_aops.selection.config.SelectorConfig`
            (`model`, `acquisition`, `seed`, `sqrt_beta`, `noise`, `ope_trust`, ...); with a
            `"support"` kind of `ope_trust`, each snapshot's distance from the data is
            `trust_feature`.
        env_factory: zero-argument env factory (or env name) for evaluation episodes.
        replay_buffer: offline data for FQE and fingerprints (the trainer's
            replay buffer works; it needs `is_init` or `step_count` entries
            for FQE's initial states).

    Keyword Args:
        every: take a snapshot every `every` calls of the hook.
        policy_getter: `trainer -> policy`; default: the loss module's
            `actor_network` or `value_network`.
        episodes_per_round: evaluation episodes spent after each snapshot.
        gamma: discount of FQE and of the episode returns.
        max_steps: cap on evaluation episode length.
        num_states: states per fingerprint.
        fqe_kwargs: extra arguments of :class:`torchrl_aops.offline.fqe.FQE`; `None`
            disables FQE (the selector then runs without OPE).
        ope: the off-policy estimates the GP fuses, each with its own fitted noise, as
            `select --ope`: `("fqe",)`, `("model",)` (the model-based estimate,
            :class:`~torchrl_aops.offline.model_based.ModelBasedOPE`) or both. The model's
            ensemble is trained once, on the buffer at the first snapshot, and every later
            snapshot is only rolled out in it (a trainer training offline reads one fixed
            buffer; FQE is refitted at each snapshot, warm-started).
        model_kwargs: settings of the model-based estimate
            (:class:`~torchrl_aops.offline.model_based.ModelBasedConfig`) beyond `gamma`
            and `seed`.
        ope_options: the settings of another registered OPE source in `ope`, by its name
            (:attr:`RunSettings.ope_options`).
        estimate_in_background: train each snapshot's estimates (but the first's) in a
            thread while the trainer goes on (default; False: wait), its round chosen without
            them; they join at the next step, :meth:`recommendation`, :meth:`state_dict` or
            :meth:`close`. Not with a `"support"` kind of `ope_trust` (it reads them at once).
        dest: trainer hook point, `"post_steps_log"` (logs the scalars) or
            `"post_optim"`.
        seed: seed of the evaluation episodes and fingerprint states.
        deploy: the deploy rule of :meth:`recommendation`: `"mean"` (the posterior
            mean's arg-max, the paper's) or `"lcb"` (of the lower confidence bound at
            `confidence`); as `select --deploy` (docs/deploy.md).
        must_beat: a bar: only a snapshot with `P(value > must_beat) >= confidence` is
            recommended; while none clears it, :meth:`recommendation` is `None` and the
            logs say `aops/qualifies` 0. `None`: no bar.
        confidence: the probability of `"lcb"` and of `must_beat`, in `(0, 1)`.
        trust_feature: what a `"support"` kind of `ope_trust` reads, as `select
            --trust-feature`: `"excess"` (the snapshot's FQE value above the data's best
            episode return), `"action"` (its actions' distance from the data's on the
            fingerprint states, those read when the fingerprint is fitted) or
            `"disagreement"` (the model ensemble's along its rollouts; `ope` with
            `"model"`).
        stop_when_confident: as `select --stop-when-confident`: a round spends no more
            episodes once the snapshot the deploy rule picks is within `tolerance` of the
            best with this probability (with `must_beat`: also once every snapshot is
            below the bar with it); :attr:`stop_reason` says why, the logs `aops/stopped`
            1. A new snapshot usually lowers that probability, and the next round spends
            again. `None`: every round spends `episodes_per_round`.
        tolerance: as `select --tolerance`: how far below the best a pick may be and
            still count as right, in return units (`None`: a fifth of the spread of the
            posterior means).
        stop_rule: as `select --stop-rule`: `"bayes"` (the GP posterior) or `"anytime"`
            (confidence sequences on the returns; needs `return_bounds`).
        return_bounds: `(low, high)`, the least and most an episode can return.
    """

    def __init__(
        self,
        selector_config: Mapping[str, Any] | None,
        env_factory: Callable[[], Any] | str,
        replay_buffer: Any,
        *,
        every: int,
        policy_getter: Callable[[Any], nn.Module] | None = None,
        episodes_per_round: int = 2,
        gamma: float = RunSettings.gamma,
        max_steps: int | None = RunSettings.max_steps,
        num_states: int = RunSettings.num_states,
        fqe_kwargs: Mapping[str, Any] | None = {},  # noqa: B006 - read only; None: no FQE
        dest: str = "post_steps_log",
        seed: int = RunSettings.seed,
        deploy: str = RunOptions.deploy,
        must_beat: float | None = RunOptions.must_beat,
        confidence: float = RunOptions.confidence,
        stop_when_confident: float | None = RunOptions.stop_when_confident,
        tolerance: float | None = RunOptions.tolerance,
        stop_rule: str = RunOptions.stop_rule,
        return_bounds: tuple[float, float] | None = RunOptions.return_bounds,
        trust_feature: str = RunSettings.trust_feature,
        ope: str | Sequence[str] = RunSettings.ope,
        model_kwargs: Mapping[str, Any] | None = None,
        ope_options: Mapping[str, Mapping[str, Any]] | None = None,
        estimate_in_background: bool = True,
    ) -> None:
        _check_schedule(every, episodes_per_round, dest, estimate_in_background)
        self._settings = _checked_settings(
            selector_config,
            env=env_factory,
            gamma=gamma,
            seed=seed,
            num_states=num_states,
            max_steps=max_steps,
            fqe=dict(fqe_kwargs or {}),
            trust_feature=trust_feature,
            ope=(ope,) if isinstance(ope, str) else tuple(ope),
            model=dict(model_kwargs or {}),
            ope_options=dict(ope_options or {}),
        )
        # The run's own checks of the deploy rule (SettingError is a ValueError naming it):
        # the casts are checked there.
        self._rule = RunOptions(
            budget=0,
            deploy=cast(DeployRule, deploy),
            must_beat=must_beat,
            confidence=confidence,
            stop_when_confident=stop_when_confident,
            tolerance=tolerance,
            stop_rule=cast(StopRule, stop_rule),
            return_bounds=return_bounds,
        )
        self.selector_config = dict(selector_config or {})
        self.env_factory = env_factory
        # Too few transitions for the estimates: refused now, not at the first snapshot.
        check_transitions(count_transitions(replay_buffer), "the off-policy estimates")
        self.replay_buffer = replay_buffer
        self.every = every
        self.policy_getter = policy_getter or _default_policy_getter
        self.episodes_per_round = episodes_per_round
        self.gamma = self._settings.gamma
        self.max_steps = max_steps
        self.num_states = num_states
        self.fqe_kwargs = None if fqe_kwargs is None else dict(fqe_kwargs)
        self.estimate_in_background = estimate_in_background and not self._settings.uses_support
        self._pending, self._pool = None, None  # (snapshot, its estimates' future); the thread
        self.dest = dest
        self.seed = self._settings.seed
        self.selector: ActivePolicySelector | None = None
        self.snapshots: list[nn.Module] = []
        self._frames: list[int] = []
        self._actions: list[torch.Tensor] = []
        self._pending_policies: list[dict[str, torch.Tensor]] | None = None
        self._fingerprint = None
        # The data's actions on the fingerprint states, read once (`trust_feature="action"`).
        self._behaviour: torch.Tensor | None = None
        self._fqe_result = None
        self._ensemble: TensorDictBase | None = None  # the model estimate's, once trained
        self._runner: RolloutRunner | None = None
        self._trainer: Any = None
        self._calls = 0
        self._next_seed = 0
        # Why the last round spent fewer episodes than `episodes_per_round` (its stopping
        # rule, `"confident"` or `"none_qualifies"`), or `None`.
        self.stop_reason: str | None = None

    # ------------------------------------------------------------ trainer API

    def register(self, trainer: Any, name: str = "aops") -> None:
        """Register as module `name` (checkpointed) and as a `dest` op of `trainer`."""
        self._trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op(self.dest, self)

    def __call__(self, *batch: Any) -> dict[str, float] | None:
        self._calls += 1
        if self._calls % self.every:
            return None
        return self.step()

    def step(self, policy: nn.Module | None = None, frames: int | None = None) -> dict[str, float]:
        """Snapshot `policy` (default: the trainer's), add it, run the round; returns the logs."""
        if policy is None:
            if self._trainer is None:
                raise ArgumentError("Pass `policy`, or register the hook in a trainer first.")
            policy = self.policy_getter(self._trainer)
        if frames is None:
            frames = int(getattr(self._trainer, "collected_frames", self._calls))
        self._join_estimates()  # the last snapshot's, if they trained in the background
        self._restore_policies(policy)
        self._add(copy.deepcopy(policy).eval(), frames)
        self._evaluate()
        return self.logs()

    def logs(self) -> dict[str, float]:
        """The `aops/...` scalars of the current state (`aops/qualifies` with a bar or lcb)."""
        if self.selector is None:
            return {}
        decision = self._decision()
        out = {
            "aops/num_candidates": float(self.selector.num_policies),
            "aops/num_rollouts": float(len(self.selector.history)),
        }
        if decision is not None:
            out["aops/qualifies"] = float(decision["qualifies"])
        if self._rule.stop_when_confident is not None:
            out["aops/stopped"] = float(self.stop_reason is not None)
            claim = self._rule.stop_claim(self.selector)
            assert claim is not None  # there is one with `stop_when_confident`
            out["aops/tolerance"] = float(claim["tolerance"])
            if "probability_good" in claim:
                out["aops/probability_good"] = float(claim["probability_good"])
        rec = self._recommend(decision)
        if rec is None:  # none clears the bar (there is one only with a decision)
            assert decision is not None
            return {"aops/expected_regret": float(decision["expected_regret"]), **out}
        return {
            "aops/recommended": float(rec.index),
            "aops/recommended_frames": float(rec.frames),
            "aops/posterior_mean": rec.posterior_mean,
            "aops/posterior_std": rec.posterior_std,
            "aops/probability_best": rec.probability_best,
            "aops/expected_regret": rec.expected_regret,
            **out,
        }

    def recommendation(self) -> Recommendation | None:
        """The snapshot to deploy now by the deploy rule (the posterior-mean arg-max by
        default), or `None` before the first snapshot and while none clears `must_beat`."""
        if self.selector is None or not self.snapshots:
            return None
        self._join_estimates()
        return self._recommend(self._decision())

    def _decision(self) -> dict[str, Any] | None:
        """The deploy rule's decision (`deploy_decision`), or `None` for the paper's rule."""
        o = self._rule
        if self.selector is None or (o.deploy == "mean" and o.must_beat is None):
            return None
        return deploy_decision(
            self.selector,
            rule=o.deploy,
            must_beat=o.must_beat,
            confidence=o.confidence,
            seed=self.seed,
        )

    def _recommend(self, decision: Mapping[str, Any] | None) -> Recommendation | None:
        """The snapshot `decision` deploys (the mean's arg-max without one), as the trace
        entry reads it (:func:`trace_entry`); `None` when none clears the bar."""
        assert self.selector is not None
        entry = trace_entry(self.selector, step=len(self.selector.history), decision=decision)
        k = entry["recommended_index"]
        if k is None:
            return None
        return Recommendation(
            index=k,
            name=entry["recommended"],
            frames=self._frames[k],
            posterior_mean=entry["posterior_mean"],
            probability_best=entry["probability_best"],
            policy=self.snapshots[k],
            posterior_std=entry["posterior_std"],
            expected_regret=entry["expected_regret"],
        )

    # ---------------------------------------------------------------- rounds

    def _add(self, policy: nn.Module, frames: int) -> None:
        from ..offline.fingerprint import PolicyFingerprint

        if self._fingerprint is None:
            self._fingerprint = PolicyFingerprint(num_states=self.num_states, seed=self.seed)
            self._fingerprint.fit(self.replay_buffer)
        actions = self._fingerprint([policy])[0]
        later = self.estimate_in_background and self.selector is not None
        n = len(self._settings.ope)  # the first snapshot's start the selector; later ones join
        values, errs, disagreement = (  # at the next step (`estimate_in_background`)
            ([math.nan] * n, [0.0] * n, math.nan) if later else self._estimates(policy)
        )
        support = self._support(values[0], actions, disagreement)
        name = f"frames-{frames}"
        if self.selector is not None and name in self.selector.names:
            name = f"{name}-{len(self.snapshots)}"
        if self.selector is None:
            with_support: dict[str, Any] = {} if support is None else {"ope_support": [support]}
            self.selector = ActivePolicySelector(
                torch.zeros(1, 1, dtype=torch.float64),
                # `(M, 1)` for M sources: the selector's `ope` is sources by candidates.
                ope=[[v] for v in values] if len(values) > 1 else values,
                ope_stderr=[[e] for e in errs] if len(values) > 1 else errs,
                names=[name],
                **with_support,
                **self.selector_config,
            )
        else:
            stacked = torch.stack([*self._actions, actions])
            row = action_distances(stacked)[-1, :-1]
            self.selector.add_policy(row, ope=values, ope_stderr=errs, name=name, support=support)
        self.snapshots.append(policy)
        self._frames.append(frames)
        self._actions.append(actions)
        if later:
            self._start_estimates(len(self.snapshots) - 1, policy)

    def _evaluate(self) -> None:
        self.stop_reason = None
        if self.episodes_per_round == 0:
            return
        selector = self.selector
        assert selector is not None  # `_add` made it
        if self._runner is None:
            self._runner = RolloutRunner(
                self.env_factory, gamma=self.gamma, max_steps=self.max_steps
            )

        def next_seed() -> int:
            self._next_seed += 1
            return episode_seed(self.seed, self._next_seed - 1)

        def stop() -> bool:
            self.stop_reason = self._rule.stop_reason(self.selector)
            return self.stop_reason is not None

        spent = run_episodes(
            self._runner,
            self.snapshots,
            budget=self.episodes_per_round,
            choose=lambda pending: selector.suggest(pending=pending),
            next_seed=next_seed,
            record=self._observe,
            stop=stop,
        )
        if spent >= self.episodes_per_round:  # the rule was read after the last one: no stop
            self.stop_reason = None

    def _observe(self, k: int, result: Any) -> None:
        """One evaluation return: observed, then logged through the trainer's logger."""
        selector = self.selector
        assert selector is not None  # a return is of a snapshot `_add` added
        selector.observe(k, result.discounted_return)
        logger = getattr(self._trainer, "logger", None)
        if logger is None:
            return
        entry = trace_entry(
            selector,
            step=len(selector.history),
            candidate=selector.names[k],
            episode_return=result.discounted_return,
            decision=self._decision(),
        )
        SelectionLogger(logger, prefix=PER_RETURN_PREFIX).log_step(entry)

    def close(self) -> None:
        """Close the evaluation environment (after the estimates still training join)."""
        self._join_estimates()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    # ----------------------------------------------------------------- state

    def state_dict(self) -> dict[str, Any]:
        """Snapshots' weights, selector state, fingerprints and counters (after the
        estimates still training join: the state is the same whenever it is taken)."""
        self._join_estimates()
        policies = self._pending_policies
        if policies is None:
            policies = [
                {k: v.detach().clone() for k, v in p.state_dict().items()} for p in self.snapshots
            ]
        return {
            "version": _STATE_VERSION,
            "settings": self._settings.record(""),  # checked on load, as --resume does
            "calls": self._calls,
            "next_seed": self._next_seed,
            "frames": list(self._frames),
            "policies": policies,
            "actions": [a.clone() for a in self._actions],
            "selector": None if self.selector is None else self.selector.state_dict(),
            "fingerprint": None
            if self._fingerprint is None
            else self._fingerprint.get_extra_state(),
            "fqe": None if self._fqe_result is None else _fqe_state(self._fqe_result),
            "behaviour": None if self._behaviour is None else self._behaviour.clone(),
            "ensemble": None if self._ensemble is None else self._ensemble.to_dict(),
        }

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`; snapshots are rebuilt on the policy of the trainer.

        Raises:
            StateMismatchError: the state was saved by a hook of other settings (`gamma`,
                `seed`, `ope`, the selector's, ...), as `select --resume` refuses; the hook
                is left as it was.
        """
        if not isinstance(state_dict, Mapping) or state_dict.get("version") != _STATE_VERSION:
            got = (
                state_dict.get("version")
                if isinstance(state_dict, Mapping)
                else type(state_dict).__name__
            )
            raise ArgumentError(
                f"Expected an ActivePolicySelectorHook state_dict of version {_STATE_VERSION}, "
                f"got {got!r}."
            )
        recorded = state_dict.get("settings")  # absent from states of before it was saved
        if recorded is not None:
            self._settings.check_resume(recorded, "", Path("the hook's state_dict"))
        from ..offline.fingerprint import PolicyFingerprint

        self._calls = int(state_dict["calls"])
        self._next_seed = int(state_dict["next_seed"])
        self._frames = [int(f) for f in state_dict["frames"]]
        self._actions = [a.clone() for a in state_dict["actions"]]
        self.selector = None
        if state_dict["selector"] is not None:
            k = len(self._frames)
            # The state holds the selector's data (its support too); these only build it.
            support: dict[str, Any] = (
                {"ope": torch.zeros(k), "ope_support": torch.zeros(k)}
                if self._settings.uses_support
                else {}
            )
            self.selector = ActivePolicySelector(
                torch.zeros(k, k, dtype=torch.float64), **support, **self.selector_config
            )
            self.selector.load_state_dict(state_dict["selector"])
        behaviour = state_dict.get("behaviour")  # absent from states of before trust_feature
        self._behaviour = None if behaviour is None else behaviour.clone()
        ensemble = state_dict.get("ensemble")  # absent from states of before `ope`
        self._ensemble = None if ensemble is None else TensorDict(ensemble)
        self._fingerprint = None
        if state_dict["fingerprint"] is not None:
            self._fingerprint = PolicyFingerprint(num_states=self.num_states, seed=self.seed)
            self._fingerprint.set_extra_state(state_dict["fingerprint"])
        fqe = state_dict["fqe"]
        self._fqe_result = None
        if fqe is not None:  # plain dicts: checkpoint adapters do not keep batch sizes
            self._fqe_result = TensorDict(
                critic=TensorDict(fqe["critic"], batch_size=[int(b) for b in fqe["critic_batch"]]),
                normalization=TensorDict(fqe["normalization"]),
            )
        self.snapshots = []
        self._pending_policies = list(state_dict["policies"])
        if self._trainer is not None:
            try:
                self._restore_policies(self.policy_getter(self._trainer))
            except ValueError:
                pass

    def _restore_policies(self, template: nn.Module) -> None:
        if self._pending_policies is None:
            return
        self.snapshots = []
        for weights in self._pending_policies:
            p = copy.deepcopy(template).eval()
            p.load_state_dict(weights)
            self.snapshots.append(p)
        self._pending_policies = None
