"""FQE's settings and result types (private helper of :mod:`.fqe`, which exports them).

:class:`FQEConfig` is the one place FQE's settings, their defaults and their
checks are written: :class:`~torchrl_aops.offline.fqe.FQE` holds one and the
batched fit (:mod:`._fqe_train`) reads nothing else, so `fqe.py` and
`_fqe_train.py` both import from here and not from each other.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from ..errors import ArgumentError, ArgumentTypeError

__all__ = ["FQEConfig", "FQEDivergenceWarning", "FQEResult"]

_ACTION_SPACES = ("auto", "continuous", "categorical", "one-hot")
_CHOICES = {
    "target_update": ("soft", "hard"),
    "loss": ("huber", "l2"),
    "bootstrap_weights": ("poisson", "exponential"),
    "action_space": _ACTION_SPACES,
}
# (name, smallest value) of the integer settings; `None` allowed for the second group.
_INTS = (
    ("num_steps", 1),
    ("batch_size", 1),
    ("num_bootstrap", 1),
    ("num_action_samples", 1),
    ("eval_every", 1),
    ("patience", 1),
    ("hard_update_period", 1),
    ("lstd_every", 0),
    ("lstd_samples", 1),
)
_OPTIONAL_INTS = (("num_actions", 1), ("min_steps", 0), ("critics_per_block", 1))
_FLOATS_AT_LEAST_0 = ("huber_delta", "early_stopping_tol", "divergence_slack", "lstd_ridge")
_BOOLS = ("early_stopping", "normalize_observations", "normalize_rewards")


@dataclass(frozen=True)
class FQEConfig:
    """Every setting of :class:`~torchrl_aops.offline.fqe.FQE`, with its default and its check.

    `FQE(policies, config=None, **overrides)` reads one of these; the fields
    are also FQE's keyword arguments (`FQE(policies, num_steps=1000)` is
    `FQE(policies, FQEConfig(num_steps=1000))`). Values are checked and
    normalised (floats, a tuple of ints, a `torch.device`) on construction,
    so a config that exists is valid; :meth:`replace` makes a changed copy.

    Attributes:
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
            default); one bool for all or one per policy (a tuple). Evaluate a
            policy the way it will be deployed.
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
            effective horizon (:attr:`resolved_min_steps`).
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
        >>> cfg = FQEConfig(num_steps=1000, hidden_sizes=[64])
        >>> cfg.hidden_sizes, cfg.resolved_min_steps
        ((64,), 500)
        >>> cfg.replace(tau=0.5).to_dict(changed_only=True)
        {'num_steps': 1000, 'hidden_sizes': [64], 'tau': 0.5}
        >>> FQEConfig.from_options(["num_steps=200", "target_update=hard"]).target_update
        'hard'
    """

    gamma: float = 0.99
    num_steps: int = 6000
    batch_size: int = 256
    lr: float = 1e-3
    hidden_sizes: tuple[int, ...] = (128, 128)
    tau: float = 0.2
    target_update: Literal["soft", "hard"] = "soft"
    hard_update_period: int = 200
    loss: Literal["huber", "l2"] = "huber"
    huber_delta: float = 1.0
    num_bootstrap: int = 3
    bootstrap_weights: Literal["poisson", "exponential"] = "poisson"
    stochastic: bool | tuple[bool, ...] = False
    num_action_samples: int = 4
    action_space: Literal["auto", "continuous", "categorical", "one-hot"] = "auto"
    num_actions: int | None = None
    holdout_fraction: float = 0.05
    early_stopping: bool = True
    eval_every: int = 100
    patience: int = 5
    early_stopping_tol: float = 5e-3
    min_steps: int | None = None
    divergence_slack: float = 0.25
    lstd_every: int = 0
    lstd_samples: int = 4096
    lstd_ridge: float = 1e-3
    normalize_observations: bool = True
    normalize_rewards: bool = True
    critics_per_block: int | None = 20
    seed: int = 0
    device: torch.device | None = None
    progress: bool | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise the fields once, here
        for name, lo, hi in (("gamma", 0.0, 1.0), ("holdout_fraction", 0.0, 1.0)):
            v = _real(name, getattr(self, name))
            if not lo <= v < hi:
                raise ArgumentError(f"Expected `{name}` in [{lo:g}, {hi:g}), got {v}.")
            set_(self, name, v)
        for name in ("tau", "lr"):
            v = _real(name, getattr(self, name))
            if not (0.0 < v <= 1.0 if name == "tau" else 0.0 < v < float("inf")):
                what = "in (0, 1]" if name == "tau" else "to be a positive finite number"
                raise ArgumentError(f"Expected `{name}` {what}, got {v}.")
            set_(self, name, v)
        for name in _FLOATS_AT_LEAST_0:
            v = _real(name, getattr(self, name))
            if not 0.0 <= v < float("inf") or (name == "huber_delta" and v == 0.0):
                bound = "> 0" if name == "huber_delta" else ">= 0"
                raise ArgumentError(f"Expected `{name}` to be a finite number {bound}, got {v}.")
            set_(self, name, v)
        for name, lo in _INTS:
            set_(self, name, _integer(name, getattr(self, name), lo))
        for name, lo in _OPTIONAL_INTS:
            v = getattr(self, name)
            set_(self, name, None if v is None else _integer(name, v, lo, optional=True))
        set_(self, "seed", _integer("seed", self.seed, None))
        for name, options in _CHOICES.items():
            if getattr(self, name) not in options:
                raise ArgumentError(f"Expected `{name}` in {options}, got {getattr(self, name)!r}.")
        for name in (*_BOOLS, "progress"):
            v = getattr(self, name)
            if name == "progress" and v is None:
                continue
            if not isinstance(v, bool | np.bool_):
                allowed = "True, False or None" if name == "progress" else "True or False"
                raise ArgumentTypeError(f"Expected `{name}` to be {allowed}, got {v!r}.")
            set_(self, name, bool(v))
        set_(self, "hidden_sizes", _hidden_sizes(self.hidden_sizes))
        set_(self, "stochastic", _stochastic(self.stochastic))
        if self.device is not None:
            try:
                set_(self, "device", torch.device(self.device))
            except (RuntimeError, TypeError) as err:
                raise ArgumentError(
                    f"Expected `device` to be None, a torch.device or a device name such as "
                    f"'cpu' or 'cuda:0', got {self.device!r} ({err})."
                ) from None

    # ------------------------------------------------------------------ derived
    @property
    def resolved_min_steps(self) -> int:
        """`min_steps`, or the steps the target network needs to span the horizon.

        `1 / (tau * (1 - gamma))` steps for soft updates,
        `hard_update_period / (1 - gamma)` for hard ones, at most `num_steps`.
        """
        if self.min_steps is not None:
            return self.min_steps
        per_backup = 1.0 / self.tau if self.target_update == "soft" else self.hard_update_period
        return min(self.num_steps, int(round(per_backup / (1.0 - self.gamma))))

    # ------------------------------------------------------------------ building
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The settings' names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **changes: Any) -> FQEConfig:
        """A copy with some settings changed (checked like the constructor's).

        Raises:
            TypeError: a name that is not a setting (the message lists them).
        """
        _check_names(changes, "FQEConfig.replace()")
        return dataclasses.replace(self, **changes) if changes else self

    @classmethod
    def parse_options(cls, options: Iterable[str]) -> dict[str, Any]:
        """`KEY=VALUE` strings (the CLI's `--fqe-option`) as typed overrides.

        A value is read as JSON where it parses (`1000`, `0.5`, `[64, 64]`,
        `true`, `null`), else as the string itself (`hard`); booleans also
        read `yes`/`no`/`on`/`off`/`1`/`0`, lists become tuples. Values are
        checked when a config is built from them (:meth:`from_options`).

        Raises:
            ValueError: an item without `=`, or a key that is not a setting
                (the message lists them).

        Examples:
            >>> FQEConfig.parse_options(["num_steps=500", "hidden_sizes=[32, 32]", "progress=no"])
            {'num_steps': 500, 'hidden_sizes': (32, 32), 'progress': False}
        """
        names = set(cls.field_names())
        out: dict[str, Any] = {}
        for item in options:
            key, sep, raw = str(item).partition("=")
            key = key.strip()
            if not sep or not key:
                raise ArgumentError(f"Expected KEY=VALUE (e.g. num_steps=1000), got {item!r}.")
            if key not in names:
                raise ArgumentError(
                    f"Expected an FQE setting as KEY in {item!r}, got {key!r}; the settings are: "
                    f"{', '.join(cls.field_names())}."
                )
            out[key] = _convert(key, raw.strip())
        return out

    @classmethod
    def from_options(cls, options: Iterable[str], **base: Any) -> FQEConfig:
        """A config from `KEY=VALUE` strings over the keyword settings `base`.

        See :meth:`parse_options` for how values are read.
        """
        _check_names(base, "FQEConfig.from_options()")
        return cls(**{**base, **cls.parse_options(options)})

    # ------------------------------------------------------------------ dict form
    def to_dict(self, *, changed_only: bool = False) -> dict[str, Any]:
        """The settings as a JSON-ready dict (tuples as lists, the device as its name).

        Stable for the same settings, so it can key a cache or be compared on
        resume; `changed_only` keeps the settings that differ from the
        defaults (then adding a setting with its default keeps old keys valid).
        """
        default = _DEFAULT if changed_only else None
        out = {}
        for name in self.field_names():
            value = getattr(self, name)
            if default is not None and value == getattr(default, name):
                continue
            if isinstance(value, tuple):
                value = list(value)
            elif isinstance(value, torch.device):
                value = str(value)
            out[name] = value
        return out


def _check_names(settings: Mapping[str, Any], where: str) -> None:
    unknown = sorted(set(settings) - set(FQEConfig.field_names()))
    if unknown:
        raise ArgumentTypeError(
            f"{where} got unknown FQE setting(s) {unknown}; the settings are: "
            f"{', '.join(FQEConfig.field_names())}."
        )


def _real(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ArgumentTypeError(f"Expected `{name}` to be a number, got {v!r}.")
    return float(v)


def _integer(name: str, v: Any, lo: int | None, optional: bool = False) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or (lo is not None and v < lo):
        what = "None or an integer" if optional else "an integer"
        bound = "" if lo is None else f" >= {lo}"
        raise ArgumentError(f"Expected `{name}` to be {what}{bound}, got {v!r}.")
    return int(v)


def _hidden_sizes(v: Any) -> tuple[int, ...]:
    if isinstance(v, str) or not isinstance(v, Iterable):
        raise ArgumentTypeError(
            f"Expected `hidden_sizes` to be a sequence of layer widths, got {v!r}."
        )
    sizes = tuple(v)
    for h in sizes:
        if isinstance(h, bool) or not isinstance(h, numbers.Integral) or h < 1:
            raise ArgumentError(f"Expected `hidden_sizes` of integers >= 1, got {v!r}.")
    return tuple(int(h) for h in sizes)


def _stochastic(v: Any) -> bool | tuple[bool, ...]:
    if isinstance(v, bool | np.bool_):
        return bool(v)
    flags = tuple(v) if isinstance(v, Iterable) and not isinstance(v, str) else None
    if flags is None or not all(isinstance(f, bool | np.bool_) for f in flags):
        raise ArgumentTypeError(
            f"Expected `stochastic` to be a bool or one bool per policy, got {v!r}."
        )
    return tuple(bool(f) for f in flags)


_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _convert(key: str, raw: str) -> Any:
    """A `--fqe-option` value as the type of setting `key` (checked later by the config)."""
    low = raw.lower()
    if key in _BOOLS or key == "progress":
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        if key == "progress" and low in ("none", "null"):
            return None
        return raw  # refused, with the expected values, when the config is built
    if low in ("none", "null"):
        return None
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        return raw
    return tuple(value) if isinstance(value, list) else value


_DEFAULT = FQEConfig()


class FQEDivergenceWarning(RuntimeWarning):
    """FQE diverged for some policies; their `value` is nan (see `FQEResult.messages`)."""


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


# Stream tags for _seed(seed, tag, ...): changing one never shifts another.
_SPLIT, _BATCHES, _BOOT, _INIT, _SAMPLE_NEXT, _SAMPLE_INIT, _LSTD = range(7)


@dataclass
class FQEResult:
    """Value estimates of `K` policies from :meth:`FQE.fit`.

    Attributes:
        value: `(K,)` estimated expected discounted return from the initial
            states, the mean over the bootstrap members; nan where diverged.
        stderr: `(K,)` standard deviation over the `B` bootstrap members of
            their value estimates (unbiased, `B - 1` in the denominator). Each
            member trains on a Poisson(1) (or exponential) reweighting of the
            transitions from its own initialisation, so this measures the
            spread of one member's estimate due to finite data and critic
            training noise, estimated from `B` values (with the default
            `B = 3`, itself noisy). It does not include the spread across FQE
            seeds beyond that (minibatch order, held-out split) nor FQE's bias
            (function approximation, too few Bellman backups, policies that go
            where the data does not): on the 24 snapshots of the cartpole
            swingup zoo, 42-62% of the errors were within 1 stderr and 75-92%
            within 2 (nominal 68% and 95%; `docs/benchmarks.md`). nan when
            `B == 1` or diverged.
        diverged: `(K,)` bool, True where the critic produced nan/inf or a
            value outside the range the rewards allow.
        messages: `K` human-readable lines, one per policy.
        member_values: `(K, B)` value estimate of every bootstrap member.
        num_steps: `(K,)` gradient steps each policy's critics were trained
            for (fewer than asked when early stopping or divergence hit).
        td_error: `(K,)` root-mean-square held-out TD error in reward units at
            the last evaluation (nan without a held-out set).
        critic: `[K, B]` TensorDict of the critics' parameters (normalised
            inputs and rewards; see `normalization`), for warm starts.
        normalization: TensorDict of the input and reward normalisation.
    """

    value: torch.Tensor
    stderr: torch.Tensor
    diverged: torch.Tensor
    messages: list[str]
    member_values: torch.Tensor
    num_steps: torch.Tensor
    td_error: torch.Tensor
    critic: TensorDictBase = field(repr=False)
    normalization: TensorDictBase = field(repr=False)

    def state_dict(self) -> TensorDictBase:
        """Critic parameters and normalisation, accepted by `fit(init_from=...)`."""
        return TensorDict(critic=self.critic, normalization=self.normalization)
