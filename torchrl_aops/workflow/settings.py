"""A selection run's settings, written once: what must match on resume, and what may change.

A run's settings come in two types, and the split is the resume rule:

- :class:`RunSettings` gives a recorded return or OPE value its meaning (the env,
  the discount, the seed, the episode cap, the fingerprint states, FQE's and the
  selector's settings; the dataset's content is added when the data is read). A
  resumed run must have the same ones.
- :class:`RunOptions` says how the budget is spent (how many episodes, how many at
  a time, where, when to stop, whether to show progress); a resumed run may change
  any of them.

Each field's default and its check are written here and nowhere else: the Python
API (:func:`~torchrl_aops.workflow.run.front.select_checkpoints`,
:class:`~torchrl_aops.workflow.run.steps.SelectionRun`) and the CLI build these two
objects and pass them around. A refused value raises :class:`SettingError`, a
`ValueError` that names the field, so the CLI can name its flag.

Examples:
    >>> s = RunSettings(env="gymnasium:CartPole-v1", gamma=0.9)
    >>> s.record("data-1")["gamma"], RunSettings.num_states
    (0.9, 1000)
    >>> RunOptions(budget=-1)
    Traceback (most recent call last):
    ...
    torchrl_aops.errors.SettingError: Expected `budget` to be a non-negative int, got -1.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from ..errors import ArgumentError, ArgumentTypeError, SettingError, StateMismatchError
from ._selector_settings import as_selector_config as as_selector_config
from ._selector_settings import recorded_selector as recorded_selector
from ._selector_settings import same_selector, selector_record
from .ope_sources import SOURCES

if TYPE_CHECKING:
    from ..selection.config import SelectorConfig

__all__ = [
    "BACKENDS",
    "DEFAULT_BUDGET",
    "DEPLOY_RULES",
    "MAX_RUN_SEED",
    "OPE_SOURCES",
    "REPORT_TOP",
    "SEED_STRIDE",
    "STOP_RULES",
    "TRUST_FEATURES",
    "RunOptions",
    "RunSettings",
    "SettingError",
    "split_overrides",
]

Backend = Literal["thread", "process", "ray"]
BACKENDS: tuple[str, ...] = ("thread", "process", "ray")
TrustFeature = Literal["excess", "action", "disagreement"]
TRUST_FEATURES: tuple[str, ...] = ("excess", "action", "disagreement")
OPE_SOURCES: tuple[str, ...] = tuple(SOURCES)  # the names `ope` takes, in the selector's order
# Episode n of a run is seeded `seed * SEED_STRIDE + n` (workflow.loop.episode_seed); a
# prime, so runs with different seeds draw apart episode seeds. The run seed is bounded so
# that every episode seed fits the 32 bits simulators take (numpy's RandomState).
SEED_STRIDE = 100_003
MAX_RUN_SEED = (2**32 - 1) // SEED_STRIDE - 1
DeployRule = Literal["mean", "lcb"]
DEPLOY_RULES: tuple[str, ...] = ("mean", "lcb")
StopRule = Literal["bayes", "anytime"]
STOP_RULES: tuple[str, ...] = ("bayes", "anytime")
# `select --budget` when it is not given. A Python caller says what it spends
# (`RunOptions.budget`, `select_checkpoints(budget=...)` have no default); the command line
# has this one, written here once.
DEFAULT_BUDGET = 100
# Candidates a report lists by posterior mean and by P(best), the rest in one line
# (`select --top`, `report --top`, `report.summary_table`, `report.markdown_summary`).
REPORT_TOP = 10


def _positive_int(name: str, value: Any, *, zero: bool = False, none: bool = False) -> None:
    if none and value is None:
        return
    low = 0 if zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        what = "a non-negative int" if zero else "a positive int"
        suffix = " or None" if none else ""
        raise SettingError(name, f"Expected `{name}` to be {what}{suffix}, got {value!r}.")


def _number(value: Any) -> bool:
    """A real number, not a bool (`True` is an int to Python, never a probability or a bar)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def plain_settings(mapping: Mapping[str, Any] | None) -> dict[str, Any]:
    """A JSON-compatible copy of keyword arguments, keys sorted, tuples as lists."""
    return {
        k: (list(v) if isinstance(v, tuple) else v) for k, v in sorted(dict(mapping or {}).items())
    }


# Keys of the recorded settings written only when they are not their default, and what their
# absence means (a run recorded before the setting existed had that default).
_ABSENT_MEANS: dict[str, Any] = {
    "ope": ["fqe"],
    "model_kwargs": {},
    "trust_feature": "excess",
    "ope_options": {},
}


@dataclass(frozen=True)
class RunSettings:
    """What gives a run's returns and OPE values their meaning; must match on resume.

    Attributes:
        env: env name (`"gymnasium:CartPole-v1"`, `"dm_control:cartpole/swingup"`),
            `"module:function"`, or a zero-argument factory (compared on resume only
            when both runs named it by a string).
        gamma: discount of FQE and of the episode returns, in `[0, 1)`.
        seed: seed of the selector, FQE, fingerprint states and episode seeds.
        num_states: dataset states per fingerprint.
        max_steps: cap on episode length (`None`: until the env is done).
        fqe: keyword arguments of :class:`~torchrl_aops.offline.fqe.FQE` beyond
            `gamma` and `seed`.
        selector: the selector's settings, a
            :class:`~torchrl_aops.selection.config.SelectorConfig`, or a mapping of its
            fields (e.g. `{"ope_trust": "support+outlier"}`), which becomes one here and is
            checked by its fields (a bad one is refused naming `selector`). Its `seed` is
            the run's: the selector is seeded with `seed`. The store records the fields that
            are not their default, and a resumed run must have an equal config.
        trust_feature: what a `"support"` kind of `ope_trust` reads for each candidate:
            `"excess"` (how far its FQE value lies above the data's best episode return,
            :func:`~torchrl_aops.offline.support.value_excess`; the data must mark episode
            starts, `is_init`) or `"action"` (the mean distance of its actions from the
            data's on the fingerprint states,
            :func:`~torchrl_aops.offline.support.support_distances`) or
            `"disagreement"` (the model-based estimate's ensemble disagreement along the
            candidate's own rollouts; needs `"model"` in `ope`). Unused otherwise.
        ope: the off-policy estimates the selector fuses, each a source with its own
            fitted noise: `("fqe",)` (the default), `("model",)` (the model-based
            estimate, :class:`~torchrl_aops.offline.model_based.ModelBasedOPE`) or both.
        model: keyword arguments of the model-based estimate
            (:class:`~torchrl_aops.offline.model_based.ModelBasedConfig`) beyond `gamma`
            and `seed`.
        ope_options: the settings of each other registered source in `ope`
            (:mod:`~torchrl_aops.workflow.ope_sources`, an entry without a settings field
            of its own), by its name: `{"name": {key: value}}`.
    """

    env: str | Callable[[], Any]
    gamma: float = 0.99
    seed: int = 0
    num_states: int = 1000
    max_steps: int | None = None
    fqe: Mapping[str, Any] = field(default_factory=dict)
    selector: SelectorConfig = field(default_factory=lambda: as_selector_config(None))
    trust_feature: TrustFeature = "excess"
    ope: tuple[str, ...] = ("fqe",)
    model: Mapping[str, Any] = field(default_factory=dict)
    ope_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (
            not isinstance(self.gamma, (int, float))
            or isinstance(self.gamma, bool)
            or not (0.0 <= float(self.gamma) < 1.0)
        ):
            raise SettingError("gamma", f"Expected `gamma` in [0, 1), got {self.gamma!r}.")
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, numbers.Integral)
            or not 0 <= self.seed <= MAX_RUN_SEED
        ):
            raise SettingError(
                "seed",
                f"Expected `seed` to be an int in [0, {MAX_RUN_SEED}], got {self.seed!r} (episode "
                f"n is seeded `seed` * {SEED_STRIDE} + n, which must fit the 32 bits "
                "simulators take).",
            )
        object.__setattr__(self, "seed", int(self.seed))
        _positive_int("num_states", self.num_states)
        _positive_int("max_steps", self.max_steps, none=True)
        if not (isinstance(self.env, str) or callable(self.env)):
            raise SettingError(
                "env",
                "Expected `env` to be an env name, 'module:function' or a zero-argument factory, "
                f"got {type(self.env).__name__}.",
            )
        object.__setattr__(self, "selector", as_selector_config(self.selector))
        for name in ("fqe", "model"):
            value = getattr(self, name)
            if value is None:
                object.__setattr__(self, name, {})
            elif not isinstance(value, Mapping):
                raise SettingError(
                    name, f"Expected `{name}` settings to be a mapping, got {type(value).__name__}."
                )
            else:
                object.__setattr__(self, name, dict(value))
        object.__setattr__(self, "gamma", float(self.gamma))
        if self.fqe:  # FQE's own settings check them (offline.fqe.FQEConfig), before any work
            from ..offline.fqe import FQEConfig

            try:
                FQEConfig(**{**self.fqe, "gamma": self.gamma, "seed": self.seed})
            except (TypeError, ValueError) as err:
                message = f"Expected `fqe` settings that FQE takes: {err}"
                raise SettingError("fqe", message) from None
        self._check_ope()
        if self.trust_feature not in TRUST_FEATURES:
            raise SettingError(
                "trust_feature",
                f"Expected `trust_feature` to be one of {TRUST_FEATURES}, got "
                f"{self.trust_feature!r}.",
            )

    def _check_ope(self) -> None:
        ope = (self.ope,) if isinstance(self.ope, str) else tuple(self.ope)
        names = tuple(SOURCES)  # the registry's now: a source registered after import too
        if not ope or len(set(ope)) != len(ope) or any(o not in names for o in ope):
            raise SettingError(
                "ope",
                f"Expected `ope` to be distinct names among {names}, got {self.ope!r}.",
            )
        object.__setattr__(self, "ope", ope)
        self._check_ope_options()
        if self.model and "model" not in ope:
            raise SettingError(
                "model",
                f"Expected `ope` to include 'model' with `model` settings, got ope={ope!r} and "
                f"model={dict(self.model)!r}: the settings would be ignored.",
            )
        if self.model:
            from ..offline.model_based import ModelBasedConfig

            try:
                ModelBasedConfig(**{**self.model, "gamma": self.gamma, "seed": self.seed})
            except (TypeError, ValueError) as err:
                message = f"Expected `model` settings that ModelBasedOPE takes: {err}"
                raise SettingError("model", message) from None
        if self.trust_feature == "disagreement" and "model" not in ope:
            raise SettingError(
                "trust_feature",
                "Expected `ope` to include 'model' with trust_feature='disagreement' (the "
                f"model's ensemble gives it), got ope={ope!r}.",
            )

    def _check_ope_options(self) -> None:
        options = {} if self.ope_options is None else self.ope_options
        if not isinstance(options, Mapping):
            raise SettingError(
                "ope_options",
                "Expected `ope_options` to be a mapping of source names to settings, got "
                f"{type(options).__name__}.",
            )
        own = [n for n, s in SOURCES.items() if s.settings is None]
        for name, value in options.items():
            if name not in own:
                raise SettingError(
                    "ope_options",
                    f"Expected `ope_options` keys among the sources without settings of their "
                    f"own {tuple(own)}, got {name!r}"
                    + (f" (its settings are `{SOURCES[name].settings}`)" if name in SOURCES else "")
                    + ".",
                )
            if name not in self.ope:
                raise SettingError(
                    "ope_options",
                    f"Expected `ope` to include {name!r} with its `ope_options`, got "
                    f"ope={self.ope!r}: the settings would be ignored.",
                )
            if not isinstance(value, Mapping):
                raise SettingError(
                    "ope_options",
                    f"Expected the `ope_options` of {name!r} to be a mapping, got "
                    f"{type(value).__name__}.",
                )
        object.__setattr__(self, "ope_options", {n: dict(v) for n, v in options.items()})

    @property
    def uses_support(self) -> bool:
        """Whether the selector's `ope_trust` reads a per-candidate support feature."""
        return "support" in self.selector.ope_trust

    @property
    def env_name(self) -> str:
        """The env as recorded: its name, or the factory's repr."""
        return self.env if isinstance(self.env, str) else repr(self.env)

    def record(self, dataset_id: str) -> dict[str, Any]:
        """The recorded form (the store's `config`), with the dataset's content id."""
        return {
            "gamma": self.gamma,
            "seed": int(self.seed),
            "num_states": int(self.num_states),
            "env": self.env_name,
            "selector_kwargs": selector_record(self.selector),
            "max_steps": self.max_steps,
            "dataset_id": dataset_id,
            "fqe_kwargs": plain_settings(self.fqe),
            # Recorded only where they are read, so runs of before them resume unchanged.
            **({"trust_feature": self.trust_feature} if self.uses_support else {}),
            **({"ope": list(self.ope)} if self.ope != ("fqe",) else {}),
            **({"model_kwargs": plain_settings(self.model)} if "model" in self.ope else {}),
            **(
                {"ope_options": {n: plain_settings(v) for n, v in self.ope_options.items()}}
                if self.ope_options
                else {}
            ),
        }

    def check_resume(self, recorded: Mapping[str, Any], dataset_id: str, where: Path) -> None:
        """Refuse to resume the run `recorded` (its store's config) with other settings.

        Raises:
            StateMismatchError: a setting, or the dataset's content, differs from the
                recorded run's (a `ValueError`; `argument` names the field).
            ArgumentError: the run is too old to say.
        """
        if not recorded:
            return
        mine = {**_ABSENT_MEANS, **self.record(dataset_id)}
        names = [k for k in mine if k != "env"]
        if not mine["env"].startswith("<") and not str(recorded.get("env", "")).startswith("<"):
            names.append("env")  # names and "module:function" strings, not factories' reprs
        for name in names:
            if name not in recorded and name in _ABSENT_MEANS:  # recorded only when not default
                recorded = {**recorded, name: _ABSENT_MEANS[name]}
            if name not in recorded:
                if name in ("max_steps", "dataset_id", "fqe_kwargs"):
                    raise ArgumentError(
                        f"The run in {str(where)!r} was recorded without `{name}` (an older "
                        "version); its returns cannot be checked against this call. Start a new "
                        "out_dir."
                    )
                continue
            if name == "selector_kwargs" and same_selector(recorded[name], self.selector):
                continue  # the same config, however it was written
            if recorded[name] != json.loads(json.dumps(mine[name])):
                what = "dataset content" if name == "dataset_id" else f"`{name}`"
                raise StateMismatchError(
                    f"Expected {what} of the resumed run to be {recorded[name]!r} as recorded in "
                    f"{str(where)!r}, got {mine[name]!r}; the recorded returns and OPE values "
                    "would mean something else. Use the same value or a new out_dir.",
                    argument="dataset" if name == "dataset_id" else name,
                    path=where,
                )


@dataclass(frozen=True)
class RunOptions:
    """How a run spends its budget; a resumed run may change every one of them.

    Attributes:
        budget: total number of online episodes (returns in the log).
        workers: episodes run in parallel; each freed worker is refilled with
            `selector.suggest(pending=<the running policies>)`.
        backend: where episodes run: `"thread"` (`env.rollout` in threads of this
            process), `"process"` (`torchrl.collectors.Evaluator` child processes) or
            `"ray"` (Ray actors, the `ray` extra).
        backend_options: options of the `"ray"` backend (`address`, `episode_timeout`, ...).
        stop_when_confident: stop once the candidate the deploy rule picks (`deploy`,
            among those that clear `must_beat`) is within `tolerance` of the best with
            this probability, in `(0, 1]`; with `must_beat`, also once every candidate is
            below the bar with this probability (none can qualify).
        tolerance: how far below the best a pick may be and still count as right, in
            return units, `>= 0` (`0`: only the best). `None` (default): a fifth of the
            spread (max - min) of the candidates' posterior means, read at each check.
        stop_rule: what `stop_when_confident` reads: `"bayes"` (default: the GP's
            posterior, `P(regret of the pick <= tolerance)`) or `"anytime"`
            (anytime-valid confidence sequences on each candidate's returns, right with
            probability at least `stop_when_confident` whatever the model; needs
            `return_bounds`; the GP still chooses the rollouts).
        return_bounds: `(low, high)`, the least and most an episode can return (e.g.
            `(0, 1000)` for an undiscounted dm-control task of 1000 steps); needed by
            `stop_rule="anytime"`, unused otherwise.
        progress: show progress bars (rich, on stderr).
        deploy: the deploy rule: `"mean"` (the arg-max of the posterior mean, the paper's)
            or `"lcb"` (the highest lower confidence bound at `confidence`, a cautious deploy).
        must_beat: a bar to clear: only a candidate whose posterior `P(value > must_beat)`
            is at least `confidence` is recommended; when none is, the run says so (the
            CLI's gate exits with its own code). `None`: no bar.
        confidence: the probability of `"lcb"` and of `must_beat`, in `(0, 1)`.
        ope_wait: the share of `budget`, in `[0, 1]`, that may be spent before the
            off-policy estimates arrive: when `floor(ope_wait * budget)` is at least 1
            they train in a background process while the first episodes run (chosen from
            the fingerprints and the returns alone) and join the posterior when they land;
            the run waits for them once that many episodes have started. `0`: every
            estimate before the first episode; `1`: never wait (a run that ends first
            reports without them). Estimates already in the run's cache are read at once.
    """

    budget: int
    workers: int = 1
    backend: Backend = "thread"
    backend_options: Mapping[str, Any] | None = None
    stop_when_confident: float | None = None
    progress: bool = True
    deploy: DeployRule = "mean"
    must_beat: float | None = None
    confidence: float = 0.95
    tolerance: float | None = None
    stop_rule: StopRule = "bayes"
    return_bounds: tuple[float, float] | None = None
    ope_wait: float = 0.1

    def __post_init__(self) -> None:
        _positive_int("budget", self.budget, zero=True)
        if not (_number(self.ope_wait) and 0.0 <= self.ope_wait <= 1.0):
            raise SettingError("ope_wait", f"Expected `ope_wait` in [0, 1], got {self.ope_wait!r}.")
        self._check_stop_rule()
        _positive_int("workers", self.workers)
        if self.stop_when_confident is not None and not (
            _number(self.stop_when_confident) and 0.0 < self.stop_when_confident <= 1.0
        ):
            raise SettingError(
                "stop_when_confident",
                f"Expected `stop_when_confident` in (0, 1], got {self.stop_when_confident!r}.",
            )
        if self.backend not in BACKENDS:
            raise SettingError(
                "backend", f"Expected `backend` to be one of {BACKENDS}, got {self.backend!r}."
            )
        if self.deploy not in DEPLOY_RULES:
            raise SettingError(
                "deploy", f"Expected `deploy` to be one of {DEPLOY_RULES}, got {self.deploy!r}."
            )
        if self.must_beat is not None and not (
            _number(self.must_beat) and math.isfinite(self.must_beat)
        ):
            raise SettingError(
                "must_beat", f"Expected `must_beat` to be a finite number, got {self.must_beat!r}."
            )
        if not (_number(self.confidence) and 0.0 < self.confidence < 1.0):
            raise SettingError(
                "confidence", f"Expected `confidence` in (0, 1), got {self.confidence!r}."
            )
        if self.backend_options and self.backend != "ray":
            raise SettingError(
                "backend_options",
                f"Expected no `backend_options` for backend={self.backend!r}, got "
                f"{sorted(self.backend_options)}.",
            )

    def _check_stop_rule(self) -> None:
        # The selection wing's own checks, so the run refuses what the selector would.
        from ..selection.anytime import check_bounds
        from ..selection.posterior import check_tolerance

        try:
            check_tolerance(self.tolerance)
        except ValueError as err:
            raise SettingError("tolerance", str(err)) from None
        if self.stop_rule not in STOP_RULES:
            raise SettingError(
                "stop_rule",
                f"Expected `stop_rule` to be one of {STOP_RULES}, got {self.stop_rule!r}.",
            )
        if self.return_bounds is not None:
            try:
                bounds = check_bounds(self.return_bounds)
            except ValueError as err:
                raise SettingError("return_bounds", str(err)) from None
            object.__setattr__(self, "return_bounds", bounds)
        if self.stop_rule == "anytime" and self.return_bounds is None:
            raise SettingError(
                "return_bounds",
                "Expected `return_bounds` (the least and most an episode can return) with "
                "stop_rule='anytime': its confidence sequences need them; got None.",
            )

    def stop_reason(self, selector: Any) -> str | None:
        """Why rolling out may stop now under these options (`stop_when_confident` at
        `tolerance`, by `stop_rule`, read by the deploy rule:
        :meth:`ActivePolicySelector.stop_reason`), or `None` to go on."""
        if self.stop_when_confident is None:
            return None
        return selector.stop_reason(
            self.stop_when_confident,
            tolerance=self.tolerance,
            rule=self.deploy,
            must_beat=self.must_beat,
            confidence=self.confidence,
            stop_rule=self.stop_rule,
            return_bounds=self.return_bounds,
        )

    @property
    def episodes_before_ope(self) -> int:
        """How many episodes may start before the run waits for the off-policy estimates."""
        return math.floor(self.ope_wait * self.budget)

    def stop_claim(self, selector: Any) -> dict[str, Any] | None:
        """What the stop reads now, for the report: the rule, the tolerance in return units
        and the claimed probability that the pick is within it (`None` without a stop)."""
        if self.stop_when_confident is None:
            return None
        tolerance = selector.tolerance() if self.tolerance is None else self.tolerance
        claim: dict[str, Any] = {
            "stop_rule": self.stop_rule,
            "threshold": self.stop_when_confident,
            "tolerance": tolerance,
            "tolerance_rule": "default (0.2 x spread of the posterior means)"
            if self.tolerance is None
            else "given",
        }
        if self.stop_rule == "bayes":
            claim["probability_good"] = selector.probability_good(tolerance)
        return claim


_SETTINGS_FIELDS = frozenset(f.name for f in fields(RunSettings))
_OPTIONS_FIELDS = frozenset(f.name for f in fields(RunOptions))
_OLD_NAMES = {"fqe_kwargs": "fqe", "selector_kwargs": "selector"}  # select_checkpoints' names


def split_overrides(
    settings: RunSettings | None,
    options: RunOptions | None,
    overrides: Mapping[str, Any],
) -> tuple[RunSettings, RunOptions]:
    """Apply keyword overrides (fields of either type) to `settings` and `options`.

    `fqe_kwargs` and `selector_kwargs` are accepted for `fqe` and `selector`.

    Raises:
        TypeError: an override names no field of either type, or a required one is missing.
        SettingError: a value is refused.
    """
    named = {_OLD_NAMES.get(k, k): v for k, v in overrides.items()}
    unknown = sorted(set(named) - _SETTINGS_FIELDS - _OPTIONS_FIELDS)
    if unknown:
        raise ArgumentTypeError(
            f"Unexpected run setting(s) {unknown}; expected fields of RunSettings "
            f"{sorted(_SETTINGS_FIELDS)} or RunOptions {sorted(_OPTIONS_FIELDS)}."
        )
    s = {k: v for k, v in named.items() if k in _SETTINGS_FIELDS}
    o = {k: v for k, v in named.items() if k in _OPTIONS_FIELDS}
    if settings is None:
        if "env" not in s:
            raise ArgumentTypeError("Expected `env` (or `settings=RunSettings(env=...)`).")
        settings = RunSettings(**s)
    elif s:
        settings = replace(settings, **s)
    if options is None:
        if "budget" not in o:
            raise ArgumentTypeError("Expected `budget` (or `options=RunOptions(budget=...)`).")
        options = RunOptions(**o)
    elif o:
        options = replace(options, **o)
    return settings, options
