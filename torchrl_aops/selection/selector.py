"""`ActivePolicySelector`: which policy to roll out next, and which one to deploy."""

from __future__ import annotations

import copy
import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import torch
from gpytorch.kernels import Kernel

from ..errors import ArgumentError, ArgumentTypeError
from . import _checks
from . import acquisition as acq
from .anytime import anytime_stop_reason, check_bounds, confidence_sequences
from .config import CUSTOM_KERNEL, SelectorConfig, make_acquisition, make_model
from .config import ModelName as ModelName  # its 0.1 home
from .distances import action_distances, as_distance_matrix
from .influence import ObservationInfluence
from .models.base import PolicyModel
from .models.gp import GPPriors
from .models.trust import TrustPriors
from .observations import MAX_ABS_RETURN, PolicyObservations, check_return
from .posterior import PolicyPosterior, _regret, _share_best, check_threshold, check_tolerance

__all__ = ["ActivePolicySelector"]

# The joint samples kept between reads of one posterior, at most (64 MB of float64: 4096 samples
# of 2048 candidates); a larger draw is made again from its seed when read.
_KEEP_SAMPLES = 4096 * 2048
# 3: the GP's priors have a nugget; states of 1 and 2 were written by a GP without one.
# 4: ... and an OPE bias (`GPPriors.ope_bias`); states of 1-3 were written without one.
_STATE_VERSION = 4
_STATE_KEYS = (
    "version",
    "config",
    "priors",
    "distances",
    "names",
    "ope",
    "ope_stderr",
    "history",
    "model",
    "fitted",
    "dirty",
    "rng",
)
# A state keeps the config's fields in "config", but for these, which it keeps in "priors" and
# "trust" (the layout of 0.1); "variance_bandwidth" and "fit_policies" are absent in early states.
_STATE_OUTSIDE_CONFIG = ("priors", "ope_trust", "trust_priors")
_STATE_CONFIG_FIELDS = frozenset(
    f.name for f in dataclasses.fields(SelectorConfig) if f.name not in _STATE_OUTSIDE_CONFIG
)
_STATE_CONFIG_OPTIONAL = frozenset({"variance_bandwidth", "fit_policies"})
# The arguments of ActivePolicySelector that are data, not settings.
_DATA_ARGUMENTS = ("distances", "ope", "ope_stderr", "names", "ope_support")
# Returns and OPE values are squared inside the models (scatter, standardisation): beyond this
# magnitude float64 overflows, so larger values are refused instead of poisoning the posterior.
MAX_ABS_VALUE = MAX_ABS_RETURN


def _vector(x, name: str, length: int | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to("cpu", torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as err:
            raise ArgumentTypeError(
                f"Expected `{name}` to be a tensor or array of numbers, got {type(x).__name__}."
            ) from err
    return t


def _check_magnitude(t: torch.Tensor, name: str) -> None:
    big = t.abs() > MAX_ABS_VALUE  # nan compares False
    if bool(big.any()):
        v = float(t[big].flatten()[0])
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_VALUE:g}, got {v:g}: values this "
            "large cannot be represented once squared; rescale them (e.g. the reward)."
        )


def _ope_matrix(ope, k: int, name: str) -> torch.Tensor:
    t = _vector(ope, name, k)
    if t.ndim == 1:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[1] != k:
        raise ArgumentError(
            f"Expected `{name}` of shape ({k},) or (M, {k}) for {k} policies, got shape "
            f"{tuple(t.shape)}."
        )
    if bool(torch.isinf(t).any()):
        raise ArgumentError(
            f"Expected `{name}` to be finite (nan marks a missing estimate), got inf."
        )
    _check_magnitude(t, name)
    return t.clone()


def _stderr_matrix(stderr, ope: torch.Tensor | None, name: str = "ope_stderr") -> torch.Tensor:
    if ope is None:
        raise ArgumentError("Got `ope_stderr` without `ope`; pass the OPE estimates too.")
    t = _ope_matrix(stderr, ope.shape[1], name)
    if t.shape != ope.shape:
        raise ArgumentError(
            f"Expected `{name}` with the shape of `ope` {tuple(ope.shape)}, got {tuple(t.shape)}."
        )
    if bool((t < 0).any()):
        raise ArgumentError(f"Expected `{name}` >= 0, got negative entries.")
    return t


def _check_return(value, k: int) -> float:
    """A return as a float, or a clear error (nothing recorded): the one rule for returns."""
    return check_return(value, of=f"policy {k}")


def _is_distance_buffer(name: str) -> bool:
    """Whether a model state entry is a copy of the `(K, K)` policy distances."""
    return name.rsplit(".", 1)[-1] in ("distances", "policy_distances")


def _distance_row(distances, k: int) -> torch.Tensor:
    """The `(K,)` distances of a new policy to the K others (a `(K + 1,)` row ends with 0)."""
    row = _vector(distances, "distances", k).flatten()
    if row.numel() == k + 1:
        if abs(float(row[-1])) > 1e-8:
            raise ArgumentError(
                "Expected the last entry of `distances` (self-distance) to be 0, got "
                f"{float(row[-1])}."
            )
        row = row[:k]
    if row.numel() != k:
        raise ArgumentError(f"Expected `distances` of length {k} (or {k + 1}), got {row.numel()}.")
    if not bool(torch.isfinite(row).all()) or bool((row < 0).any()):
        raise ArgumentError("Expected `distances` to be finite and non-negative.")
    return row


def _resolve_config(
    config: SelectorConfig | None, overrides: dict[str, Any]
) -> tuple[SelectorConfig, Kernel | None]:
    """The selector's config (`config` with `overrides`) and its GPyTorch kernel, if any."""
    if config is not None and not isinstance(config, SelectorConfig):
        raise ArgumentTypeError(
            f"Expected `config` to be a SelectorConfig or None, got {type(config).__name__}; "
            "SelectorConfig.from_dict(options) reads a dict."
        )
    fields = SelectorConfig.__dataclass_fields__
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ArgumentTypeError(
            f"ActivePolicySelector() got unexpected keyword arguments {unknown}; expected the "
            f"data arguments {list(_DATA_ARGUMENTS)}, `config`, or fields of SelectorConfig "
            f"{sorted(fields)}."
        )
    kernel = overrides.get("kernel")
    if isinstance(kernel, Kernel):
        overrides = {**overrides, "kernel": CUSTOM_KERNEL}
        kernel = copy.deepcopy(kernel)  # a private copy: its parameters are fitted
    elif kernel is not None and not isinstance(kernel, str):
        raise ArgumentTypeError(
            "Expected `kernel` to be a kernel name or a gpytorch.kernels.Kernel, got "
            f"{type(kernel).__name__}."
        )
    elif kernel == CUSTOM_KERNEL:
        raise ArgumentError("Pass the GPyTorch kernel object itself as `kernel`, not 'custom'.")
    else:
        kernel = None
    config = (
        SelectorConfig(**overrides) if config is None else dataclasses.replace(config, **overrides)
    )
    if config.kernel == CUSTOM_KERNEL and kernel is None:
        raise ArgumentError(
            "Expected the GPyTorch kernel object as `kernel=` with a config whose kernel is "
            "'custom', got none; pass ActivePolicySelector(..., config=config, kernel=my_kernel)."
        )
    return config, kernel


def _check_support(config: SelectorConfig, support, k: int, has_ope: bool) -> torch.Tensor | None:
    """The `(K,)` `ope_support` as a tensor (or None), checked against `config.ope_trust`."""
    kind = config.ope_trust
    support_t = None
    if support is not None:
        support_t = _vector(support, "ope_support", k).flatten()
        if support_t.numel() != k:
            raise ArgumentError(
                f"Expected `ope_support` of shape ({k},) for {k} policies, got shape "
                f"{tuple(support_t.shape)}."
            )
        if not bool(torch.isfinite(support_t).all()) or bool((support_t < 0).any()):
            raise ArgumentError(
                f"Expected `ope_support` to be finite and >= 0, got {support_t.tolist()}."
            )
    if "support" in kind and support_t is None:
        raise ArgumentError(
            f"Expected `ope_support` (one distance from the data per policy) with "
            f"ope_trust={kind!r}, got None."
        )
    if kind != "shared" and not has_ope:
        raise ArgumentError(
            f"Expected `ope` with ope_trust={kind!r} (it scales the OPE noise), got None."
        )
    return support_t


def _config_of_state(state: dict) -> tuple[SelectorConfig, Any]:
    """The config of a saved state, and its saved `ope_support` (unchecked)."""
    raw = state["config"]
    if not isinstance(raw, dict):
        raise ArgumentTypeError(f"Expected `config` to be a dict, got {type(raw).__name__}.")
    missing = sorted(_STATE_CONFIG_FIELDS - _STATE_CONFIG_OPTIONAL - set(raw))
    if missing:
        raise ArgumentError(f"Expected selector options {missing} in `config`.")
    unknown = sorted(set(raw) - _STATE_CONFIG_FIELDS)
    if unknown:
        raise ArgumentError(f"Unknown selector options {unknown} in `config`.")
    priors = state["priors"]
    if priors is not None and not isinstance(priors, (dict, GPPriors)):
        raise ArgumentTypeError(
            f"Expected `priors` as a dict or None, got {type(priors).__name__}."
        )
    if state.get("version") in (1, 2, 3) and raw.get("model", "gp") == "gp":
        # Written by a GP without a nugget (1, 2; by default none in 3 either) or an OPE bias
        # (1-3), whose default OPE-noise prior was (1.0, 5.0): it continues as that model did.
        if priors is None:
            priors = GPPriors(nugget=None, ope_bias=None, ope_noise=(1.0, 5.0))
        elif isinstance(priors, dict):
            priors = {"nugget": None, "ope_bias": None, **priors}
    trust = state.get("trust") or {"kind": "shared"}  # absent before 0.2
    if not isinstance(trust, dict):
        raise ArgumentTypeError(f"Expected `trust` as a dict or None, got {type(trust).__name__}.")
    tp = trust.get("priors")
    options = {
        **raw,
        "priors": priors,
        "ope_trust": trust.get("kind"),
        "trust_priors": None if tp is None else TrustPriors(tuple(tp[0]), float(tp[1])),
    }
    return SelectorConfig.from_dict(options), trust.get("support")


def _load_model_state(
    model: PolicyModel, model_state, config: SelectorConfig, k: int, *, with_distances
) -> None:
    """Load a saved model state into the model just made for it (a clear error if it misfits).

    `with_distances` is the state's own distances (None: saved without them, so the model's
    copies of the distances are those it was just made with).
    """
    if model_state is None:  # version 1 of the independent model
        model_state = {}
    if not isinstance(model_state, dict) or not all(
        isinstance(v, torch.Tensor) for v in model_state.values()
    ):
        raise ArgumentTypeError("Expected `model` as a dict of tensors in the selector state_dict.")
    if with_distances is None:
        model_state = dict(model_state)
        for name, t in model.state_dict().items():
            if _is_distance_buffer(name):
                model_state.setdefault(name, t)
    try:
        model.load_state_dict(model_state)
    except (KeyError, RuntimeError, ValueError) as err:
        raise ArgumentError(
            f"The `model` state does not fit a {config.model!r} model of {k} policies "
            f"with kernel {config.kernel!r}: {err}"
        ) from None


class ActivePolicySelector:
    """Active offline policy selection over K candidate policies (A-OPS).

    A model (a GP over policies whose kernel is a function of policy
    distances, or independent arms) turns the OPE estimates and the returns
    observed so far into a posterior over the policies' values; an acquisition
    function (UCB by default) turns it into the next policy to roll out, and the
    recommendation is the arg-max of the posterior mean.

    The settings are a :class:`~torchrl_aops.selection.config.SelectorConfig`,
    given whole (`config=`), field by field (`sqrt_beta=3.0`, ...), or both
    (the fields replace those of `config`); :attr:`config` is the selector's.

    Args:
        distances: `(K, K)` policy distances (tensor or array), e.g. from
            :func:`torchrl_aops.action_distances` of action fingerprints.
        ope: `(K,)` OPE estimates, `(M, K)` from M OPE sources (nan: missing),
            or None.
        ope_stderr: known standard errors of `ope`, same shape (e.g. FQE's
            bootstrap errors), or None.
        names: optional K distinct policy names, accepted wherever an index is.
        ope_support: `(K,)` non-negative distance of each policy from the
            offline data's support, e.g.
            :func:`torchrl_aops.offline.support.support_distances`; needed by
            the `"support"` kinds of `ope_trust`.
        config: the settings (default: `SelectorConfig()`).
        **overrides: fields of :class:`~torchrl_aops.selection.config.SelectorConfig`
            (`model`, `acquisition`, `seed`, `kernel`, `noise`, `sqrt_beta`,
            `priors`, `ope_trust`, ...; see there). `kernel` may also be any
            :class:`gpytorch.kernels.Kernel` over policy indices (float inputs
            `(K, 1)`), e.g. the fingerprint distance combined with a distance
            between checkpoints' training steps,
            `scaled_distance_kernel(d_fp) + scaled_distance_kernel(d_steps)`
            (:func:`torchrl_aops.selection.models.kernels.scaled_distance_kernel`);
            the config then says `kernel="custom"`. A kernel object is copied;
            its parameters are fitted (MAP, under its registered priors)
            through autograd over the same likelihood, see
            :class:`~torchrl_aops.selection.models.gp.PolicyGP`. A selector
            with a kernel object cannot `add_policy`, and loads only states
            saved with a kernel of the same structure.

    Examples:
        >>> import torch
        >>> d = torch.tensor([[0.0, 0.2, 1.0], [0.2, 0.0, 1.0], [1.0, 1.0, 0.0]])
        >>> sel = ActivePolicySelector(d, ope=[10.0, 12.0, 5.0], seed=0)
        >>> k = sel.suggest()
        >>> sel.observe(k, 11.0)
        >>> sel.recommend() in (0, 1, 2)
        True
        >>> mean, std = sel.posterior()
        >>> mean.shape, std.shape
        (torch.Size([3]), torch.Size([3]))
        >>> sel.config.sqrt_beta
        5.0
        >>> same = ActivePolicySelector(d, ope=[10.0, 12.0, 5.0], config=SelectorConfig(seed=0))
        >>> same.config == sel.config
        True
    """

    _config: SelectorConfig
    _kernel: Kernel | None  # a user's GPyTorch kernel (a private copy), if any
    _support: torch.Tensor | None  # `(K,)` distances from the data's support, if given
    _distances: torch.Tensor
    _names: list[str]
    _obs: PolicyObservations
    _history: list[tuple[int, float]]
    _generator: torch.Generator
    _acquisition: acq.Acquisition
    _model: PolicyModel
    _fitted: bool  # has the model ever been fitted
    _dirty: bool  # observations changed since the last fit
    _posterior: PolicyPosterior | None

    def __init__(
        self,
        distances,
        ope=None,
        *,
        ope_stderr=None,
        names: Sequence[str] | None = None,
        ope_support=None,
        config: SelectorConfig | None = None,
        **overrides: Any,
    ):
        d = as_distance_matrix(distances)
        k = d.shape[0]
        config, kernel = _resolve_config(config, overrides)
        support = _check_support(config, ope_support, k, ope is not None)
        ope_t = None if ope is None else _ope_matrix(ope, k, "ope")
        stderr_t = None if ope_stderr is None else _stderr_matrix(ope_stderr, ope_t)
        self._names = self._check_names(names, k)
        self._config = config
        self._kernel = kernel
        self._support = support
        self._distances = d
        self._obs = PolicyObservations.empty(k, ope=ope_t, ope_stderr=stderr_t)
        self._history = []
        self._generator = torch.Generator().manual_seed(config.seed)
        self._acquisition = make_acquisition(config, self._generator)
        self._model = make_model(
            config, d, num_ope_sources=self._obs.num_sources, support=support, kernel=kernel
        )
        self._fitted = False
        self._dirty = True
        self._posterior = None
        # (posterior, num_samples, P(best), regret of the recommendation): one draw per state
        self._sampled: (
            tuple[PolicyPosterior, int, torch.Tensor, float, torch.Tensor | None] | None
        ) = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_fingerprints(cls, actions, ope=None, *, metric="auto", scale=None, **kwargs):
        """Build a selector from `(K, S, *action_shape)` actions of K policies on S shared states.

        The distance is the mean Euclidean distance between actions (Hamming
        for integer actions), see :func:`torchrl_aops.action_distances`.
        """
        return cls(action_distances(actions, metric=metric, scale=scale), ope, **kwargs)

    @staticmethod
    def _check_names(names, k: int) -> list[str]:
        if names is None:
            return [str(i) for i in range(k)]
        names = list(names)
        if len(names) != k:
            raise ArgumentError(f"Expected {k} `names`, one per policy, got {len(names)}.")
        if not all(isinstance(n, str) for n in names):
            raise ArgumentTypeError("Expected `names` to be strings.")
        if len(set(names)) != k:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ArgumentError(f"Expected distinct `names`, got duplicates {dup}.")
        return names

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> SelectorConfig:
        """The selector's settings (frozen; `dataclasses.replace` makes a changed copy)."""
        return self._config

    @property
    def num_policies(self) -> int:
        return self._distances.shape[0]

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def distances(self) -> torch.Tensor:
        return self._distances.clone()

    @property
    def counts(self) -> torch.Tensor:
        """`(K,)` number of returns observed per policy."""
        return self._obs.count.to(torch.long)

    @property
    def history(self) -> list[tuple[int, float]]:
        """Every observation `(policy index, return)` in order."""
        return list(self._history)

    @property
    def model(self):
        return self._model

    @property
    def observations(self) -> PolicyObservations:
        return self._obs.clone()

    def index(self, policy: int | str) -> int:
        """The index of a policy given by index or name."""
        if isinstance(policy, str):
            try:
                return self._names.index(policy)
            except ValueError:
                raise ArgumentError(
                    f"Unknown policy name {policy!r}; known names: {self._names[:10]}..."
                ) from None
        if isinstance(policy, (bool, np.bool_)) or not isinstance(
            policy, (numbers.Integral, torch.Tensor)
        ):
            raise ArgumentTypeError(
                f"Expected `policy` to be an int index or a name, got {type(policy).__name__}."
            )
        if isinstance(policy, torch.Tensor):
            if policy.numel() != 1 or policy.is_floating_point():
                raise ArgumentTypeError(
                    f"Expected `policy` to be an integer scalar, got tensor {policy!r}."
                )
            policy = int(policy)
        policy = int(policy)
        if not 0 <= policy < self.num_policies:
            raise ArgumentError(f"Expected `policy` in [0, {self.num_policies}), got {policy}.")
        return policy

    # ------------------------------------------------------------------ core loop
    def observe(self, policy: int | str, value: float) -> None:
        """Record one episodic (discounted) return of `policy`.

        Raises:
            ValueError: unknown policy, or a nan, infinite or unrepresentably large
                (beyond `1e100`) return (nothing is recorded).
            TypeError: a non-numeric return.
        """
        k = self.index(policy)
        value = _check_return(value, k)
        self._obs.add_return(k, value)
        self._history.append((k, value))
        self._dirty = True
        self._posterior = None

    def observe_many(self, policies: Sequence[int | str], values: Sequence[float]) -> None:
        """Record several returns; all are validated before any is recorded."""
        policies, values = list(policies), list(values)
        if len(policies) != len(values):
            raise ArgumentError(
                f"Expected as many `values` as `policies`, got {len(values)} and {len(policies)}."
            )
        checked = []
        for p, v in zip(policies, values, strict=True):
            k = self.index(p)  # validates without recording
            try:
                checked.append((k, _check_return(v, k)))
            except (TypeError, ValueError) as err:
                raise type(err)(f"Bad entry of `values` for policy {p!r}: {err}") from None
        for k, v in checked:
            self.observe(k, v)

    def _refit(self) -> None:
        if not self._dirty:
            return
        every = self._config.refit_every or max(1, self.num_policies // 100)
        if not self._fitted:
            self._model.fit(self._obs, max_iter=200, warm_start=False)
        elif len(self._history) <= 10 or len(self._history) % every == 0:
            self._model.fit(self._obs, max_iter=self._config.refit_max_iter)
        self._fitted = True
        self._dirty = False
        self._posterior = None

    def fit(self) -> None:
        """Refit the model to everything observed (done lazily by the other calls)."""
        self._refit()

    def _current_posterior(self) -> PolicyPosterior:
        self._refit()
        if self._posterior is None:
            self._posterior = self._model.posterior(self._obs)
            self._sampled = None  # drawn from the old posterior: let it go
        return self._posterior

    def posterior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and standard deviation of each policy's value, `(K,)` each."""
        post = self._current_posterior()
        return post.mean.clone(), post.std.clone()

    def joint_posterior(self) -> PolicyPosterior:
        """The joint posterior (mean and `(K, K)` covariance)."""
        return self._current_posterior()

    def observation_influence(self) -> ObservationInfluence:
        """Which observations each posterior mean leaned on: returns, others' returns, OPE.

        The weight of each kind of observation in each policy's posterior mean,
        from the fitted model (:mod:`torchrl_aops.selection.influence`);
        `.leaned_on(names)` gives them as shares per policy.

        Raises:
            TypeError: the model has no `observation_influence` (a custom model).

        Examples:
            >>> sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0],
            ...                            model="independent")
            >>> sel.observe(0, 1.5)
            >>> sel.observation_influence().leaned_on(["fqe"])[0]
            {'returns': 0.5, 'other_returns': 0.0, 'fqe': 0.5}
        """
        influence = getattr(self._model, "observation_influence", None)
        if influence is None:
            raise ArgumentTypeError(
                f"Expected a model with `observation_influence(obs)`, got "
                f"{type(self._model).__name__}; the GP and the independent model have one."
            )
        return influence(self._obs, self._current_posterior())

    def recommend(self) -> int:
        """The policy to deploy: the arg-max of the posterior mean."""
        return int(self._current_posterior().mean.argmax())

    def recommend_name(self) -> str:
        return self._names[self.recommend()]

    def _random_phase(self, num_pending: int) -> bool:
        return (
            self._obs.num_sources == 0
            and len(self._history) + num_pending < self._config.initial_random
        )

    @overload
    def suggest(self, n: None = None, *, pending: Sequence[int | str] = ()) -> int: ...

    @overload
    def suggest(self, n: int, *, pending: Sequence[int | str] = ()) -> list[int]: ...

    def suggest(
        self, n: int | None = None, *, pending: Sequence[int | str] = ()
    ) -> int | list[int]:
        """The next policy to roll out, or a batch of `n` for parallel rollouts.

        Without OPE the first `initial_random` suggestions are uniform (the
        paper's recipe). A batch conditions on the pending suggestions as if
        their posterior mean had been observed ("kriging believer"), so it
        spreads over policies the way sequential suggestions would, instead of
        repeating the arg-max; Thompson sampling draws one joint sample per
        suggestion.

        Args:
            n: batch size; None returns a single int.
            pending: policies (indices or names) whose rollouts are running and
                not yet observed, e.g. on other workers. The suggestion
                conditions on them the same way, so a worker that frees up
                early can be refilled without waiting for the others.

        Examples:
            >>> sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0], seed=0)
            >>> first = sel.suggest()
            >>> isinstance(sel.suggest(pending=[first]), int)
            True
        """
        if isinstance(pending, (str, numbers.Integral, torch.Tensor)):
            raise ArgumentTypeError(
                f"Expected `pending` to be a sequence of policies, got {type(pending).__name__}."
            )
        running = []
        for p in pending:
            try:
                running.append(self.index(p))
            except (TypeError, ValueError) as err:
                raise type(err)(f"Bad entry {p!r} in `pending`: {err}") from None
        if n is None:
            return self._suggest_batch(1, running)[0]
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ArgumentError(f"Expected `n` to be a positive int, got {n!r}.")
        return self._suggest_batch(int(n), running)

    def _suggest_batch(self, n: int, pending: Sequence[int] = ()) -> list[int]:
        post = self._current_posterior()
        believe = self._acquisition.conditions_on_pending
        fantasy = None

        def believed(post, ks):
            # Condition on `ks` as if their posterior means had been observed.
            nonlocal fantasy
            if not (believe and ks):
                return post
            fantasy = self._obs.clone() if fantasy is None else fantasy
            for k in ks:
                fantasy.add_return(k, float(post.mean[k]))
            return self._model.posterior(fantasy)

        post = believed(post, list(pending))
        out: list[int] = []
        for i in range(n):
            if self._random_phase(len(pending) + i):
                out.append(int(torch.randint(self.num_policies, (1,), generator=self._generator)))
                continue
            k = acq.select(self._acquisition(post), self._generator)
            out.append(k)
            if i + 1 < n:
                post = believed(post, [k])
        return out

    # ------------------------------------------------------------------ beyond the paper
    def _sample_generator(self) -> torch.Generator:
        # Independent of the suggestion stream, so asking never changes what comes next.
        return torch.Generator().manual_seed(self._config.seed * 1_000_003 + len(self._history))

    def probability_best(self, num_samples: int = 4096) -> torch.Tensor:
        """`(K,)` posterior probability that each policy is the best, from joint samples."""
        return self.probability_best_and_regret(num_samples)[0].clone()

    def tolerance(self) -> float:
        """The stop's default tolerance now, in return units: a share
        (:data:`~torchrl_aops.selection.posterior.DEFAULT_TOLERANCE_SHARE`, 0.2) of the
        spread `max - min` of the candidates' posterior means."""
        return self._current_posterior().default_tolerance()

    def probability_good(
        self, tolerance: float | None = None, *, policy: int | str | None = None,
        num_samples: int = 4096,
    ) -> float:  # fmt: skip
        """Posterior probability that `policy` (default: the recommendation) is within
        `tolerance` of the best (None: :meth:`tolerance`; 0: that it is the best), from
        the same joint samples as :meth:`probability_best_and_regret`."""
        k = self.recommend() if policy is None else self.index(policy)
        return self._current_posterior().probability_good(
            k, tolerance, samples=self._samples(num_samples)
        )

    def confidence_sequences(
        self, return_bounds: tuple[float, float], confidence: float = 0.95
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`(K,)` lower and upper ends of each candidate's anytime-valid interval on its mean
        return, jointly valid with probability `confidence` at every time
        (:func:`~torchrl_aops.selection.anytime.confidence_sequences`; they read the
        returns only, not the model). `return_bounds`: `(low, high)` no episode goes beyond."""
        return confidence_sequences(self._history, self.num_policies, return_bounds, confidence)

    def stop_reason(
        self,
        threshold: float,
        *,
        tolerance: float | None = None,
        rule: str = "mean",
        must_beat: float | None = None,
        confidence: float = 0.95,
        num_samples: int = 4096,
        stop_rule: str = "bayes",
        return_bounds: tuple[float, float] | None = None,
    ) -> str | None:
        """Why rolling out may stop now under a deploy rule (`"confident"`,
        `"none_qualifies"`), or `None`.

        `stop_rule="bayes"` (default): :meth:`PolicyPosterior.stop_reason`, the pick within
        `tolerance` of the best with posterior probability `threshold` (None: the default
        tolerance, :meth:`tolerance`), from the selector's own sample stream (so
        :meth:`probability_best` agrees with it).

        `stop_rule="anytime"`: the same claims read from anytime-valid confidence
        sequences on the returns at `threshold` (:meth:`confidence_sequences`, which need
        `return_bounds`), right with probability at least `threshold` whatever the model:
        `"confident"` once the pick's lower end plus the tolerance reaches every other
        candidate's upper end (and, with `must_beat`, its lower end is above the bar);
        `"none_qualifies"` once every upper end is below `must_beat`.
        """
        if stop_rule not in ("bayes", "anytime"):
            raise ArgumentError(f"Expected `stop_rule` in ('bayes', 'anytime'), got {stop_rule!r}.")
        post = self._current_posterior()
        if stop_rule == "anytime":
            if return_bounds is None:
                raise ArgumentError(
                    "Expected `return_bounds` (the least and most an episode can return) with "
                    "stop_rule='anytime', got None."
                )
            bounds, tol = check_bounds(return_bounds), check_tolerance(tolerance)
            if check_threshold(threshold) == 1.0:
                return None  # certainty: no finite number of episodes gives it
            lower, upper = self.confidence_sequences(bounds, float(threshold))
            pick = post.pick(rule, must_beat=must_beat, confidence=confidence)  # type: ignore[arg-type]
            if pick is None:  # the deploy rule's own bar: pick the best by the mean to test
                pick = int(post.mean.argmax())
            return anytime_stop_reason(
                pick,
                lower,
                upper,
                post.default_tolerance() if tol is None else tol,
                must_beat=must_beat,
            )
        return post.stop_reason(
            threshold,
            tolerance=tolerance,
            rule=rule,  # type: ignore[arg-type]
            must_beat=must_beat,
            confidence=confidence,
            samples=self._samples(num_samples),
        )

    def expected_regret(self, num_samples: int = 4096) -> float:
        """Posterior expected simple regret of the current recommendation.

        A caller can stop rolling out once this falls below what a wrong
        choice would cost.
        """
        return self.probability_best_and_regret(num_samples)[1]

    def probability_best_and_regret(self, num_samples: int = 4096) -> tuple[torch.Tensor, float]:
        """:meth:`probability_best` and :meth:`expected_regret` from one set of joint samples.

        The same numbers as the two calls: the joint samples are drawn once per posterior
        (the selector's own stream, seeded by the number of returns) and kept until the
        posterior changes, so asking again (the trace, the stopping rule, the report) is free.

        Examples:
            >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])
            >>> sel.observe(1, 2.5)
            >>> p, regret = sel.probability_best_and_regret()
            >>> bool((p == sel.probability_best()).all()), regret == sel.expected_regret()
            (True, True)
        """
        cached = self._draw(num_samples)
        return cached[2].clone(), cached[3]

    def _samples(self, num_samples: int) -> torch.Tensor:
        """The `(S, K)` joint samples of the current posterior (drawn once, then kept; beyond
        `_KEEP_SAMPLES` values drawn again from the same seed, the same numbers)."""
        kept = self._draw(num_samples)[4]
        if kept is not None:
            return kept
        return self._current_posterior().sample(num_samples, self._sample_generator())

    def _draw(self, num_samples: int):
        num_samples = _checks.integer(num_samples, "num_samples", lo=1)
        post, cached = self._current_posterior(), self._sampled
        if cached is None or cached[0] is not post or cached[1] != num_samples:
            s = post.sample(num_samples, self._sample_generator())
            k = int(post.mean.argmax())
            keep = s if s.numel() <= _KEEP_SAMPLES else None
            cached = self._sampled = (post, num_samples, _share_best(s), _regret(s, k), keep)
        return cached

    # ------------------------------------------------------------------ growing the set
    def add_policy(
        self,
        distances,
        ope=None,
        *,
        ope_stderr=None,
        name: str | None = None,
        support: float | None = None,
    ) -> int:
        """Add a candidate (e.g. a new checkpoint during training); returns its index.

        Args:
            distances: `(K,)` distances of the new policy to the existing ones
                (or `(K + 1,)` ending with its zero self-distance).
            ope: its OPE estimate, `(M,)` for M sources, or None (missing).
            ope_stderr: its known OPE standard error(s), if the selector has them.
            name: its name (default: its index).
            support: its distance from the data's support, if the selector
                has `ope_support` (needed with a `"support"` `ope_trust`).

        Raises:
            ValueError: bad input, or a model that cannot grow (a GP with a
                custom kernel, whose inputs cannot be extended); nothing is changed.
        """
        k = self.num_policies
        row = _distance_row(distances, k)
        col, err_col = self._new_ope_column(ope, ope_stderr)
        own_support = self._support
        if support is not None and own_support is None:
            raise ArgumentError("This selector has no `ope_support`; pass `support=None`.")
        if own_support is not None:
            if support is None or not math.isfinite(float(support)) or float(support) < 0:
                raise ArgumentError(
                    "Expected `support` (a finite distance >= 0) for the new policy of a selector "
                    f"with `ope_support`, got {support!r}."
                )
        name = str(k) if name is None else name
        if not isinstance(name, str):
            raise ArgumentTypeError(f"Expected `name` to be a string, got {type(name).__name__}.")
        if name in self._names:
            raise ArgumentError(f"Expected a new policy name, got {name!r} which is already used.")
        d = torch.zeros(k + 1, k + 1, dtype=torch.float64)
        d[:k, :k] = self._distances
        d[k, :k] = row
        d[:k, k] = row
        d = as_distance_matrix(d)
        self._model.set_distances(d)  # first: a model that cannot grow refuses, changing nothing
        self._distances = d
        self._obs.extend(col, err_col)
        self._names.append(name)
        if own_support is not None:
            extra = torch.tensor([float(support)], dtype=torch.float64)  # type: ignore[arg-type]
            self._support = torch.cat([own_support, extra])
            trust = getattr(self._model, "trust", None)
            if trust is not None and trust.use_support:
                trust.set_support(self._support)
        self._dirty = True
        self._posterior = None
        return k

    def _new_ope_column(self, ope, ope_stderr) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The `(M,)` OPE estimates (nan: missing) and standard errors of a new policy."""
        m = self._obs.num_sources
        if ope is None:
            col = torch.full((m,), float("nan"), dtype=torch.float64)
        else:
            if m == 0:
                raise ArgumentError(
                    "This selector was built without OPE; pass `ope=None` for new policies."
                )
            col = _vector(ope, "ope", m).flatten()
            if col.numel() != m or bool(torch.isinf(col).any()):
                raise ArgumentError(f"Expected `ope` with {m} finite value(s), got {col.tolist()}.")
            _check_magnitude(col, "ope")
        err_col = None
        if ope_stderr is not None:
            if self._obs.ope_stderr is None:
                raise ArgumentError("This selector has no `ope_stderr`; pass `ope_stderr=None`.")
            err_col = _vector(ope_stderr, "ope_stderr", m).flatten()
            if (
                err_col.numel() != m
                or bool((err_col < 0).any())
                or bool(torch.isinf(err_col).any())
            ):
                raise ArgumentError(
                    f"Expected `ope_stderr` with {m} finite value(s) >= 0 (nan: unknown), got "
                    f"{err_col.tolist()}."
                )
            _check_magnitude(err_col, "ope_stderr")
        return col, err_col

    # ------------------------------------------------------------------ persistence
    def state_dict(self, *, distances: bool = True) -> dict:
        """Everything needed to resume exactly: config, data, hyper-parameters, RNG.

        Plain data only (tensors, strings, numbers, lists, dicts, None), so
        `torch.load(path, weights_only=True)` reads a saved state.

        Args:
            distances: include the `(K, K)` distances (default). False leaves
                them out (`"distances": None`, and none in the model's state),
                so a state saved after every observation costs `O(K)`, not
                `O(K^2)`, when the distances are kept elsewhere; pass them to
                :meth:`load_state_dict` then.
        """
        c = self._config
        config = {k: v for k, v in c.to_dict().items() if k in _STATE_CONFIG_FIELDS}
        return {
            "version": _STATE_VERSION,
            "config": config,
            "priors": None if c.priors is None else c.priors.to_dict(),
            "trust": {
                "kind": c.ope_trust,
                "support": None if self._support is None else self._support.clone(),
                "priors": None
                if c.trust_priors is None
                else list(dataclasses.astuple(c.trust_priors)),
            },
            "distances": self._distances.clone() if distances else None,
            "names": list(self._names),
            "ope": self._obs.ope.clone(),
            "ope_stderr": None if self._obs.ope_stderr is None else self._obs.ope_stderr.clone(),
            "history": {
                "policy": torch.tensor([k for k, _ in self._history], dtype=torch.long),
                "value": torch.tensor([v for _, v in self._history], dtype=torch.float64),
            },
            "model": {
                n: t.detach().clone()
                for n, t in self._model.state_dict().items()
                if distances or not _is_distance_buffer(n)
            },
            "fitted": self._fitted,
            "dirty": self._dirty,
            "rng": self._generator.get_state(),
        }

    def load_state_dict(self, state: dict, *, distances=None) -> None:
        """Restore a :meth:`state_dict`; later suggestions are identical to the saved run's.

        Everything is validated before anything is assigned: a refused state
        leaves the selector unchanged. States of version 1 (before 0.2, with a
        pickled `GPPriors`) are read too.

        Args:
            state: a :meth:`state_dict`.
            distances: the `(K, K)` distances of a state saved with
                `distances=False` (required then, refused otherwise).

        Raises:
            ValueError: a missing key, an unknown version or option, an index
                out of range, names of the wrong length, a nan return, ...
            TypeError: a value of the wrong type.
        """
        if not isinstance(state, dict):
            raise ArgumentTypeError(
                f"Expected a selector state_dict (a dict), got {type(state).__name__}."
            )
        version = state.get("version")
        if version not in (1, 2, 3, _STATE_VERSION):
            raise ArgumentError(
                f"Expected a selector state_dict of version 1, 2, 3 or {_STATE_VERSION}, got "
                f"{version!r}."
            )
        missing = [key for key in _STATE_KEYS if key not in state]
        if missing:
            raise ArgumentError(f"Expected keys {missing} in the selector state_dict.")
        config, saved_support = _config_of_state(state)
        if config.kernel == CUSTOM_KERNEL and self._kernel is None:
            raise ArgumentError(
                "This state was saved by a selector with a custom GPyTorch kernel; build the "
                "selector with a kernel of the same structure (`kernel=`) to load it."
            )
        if (state["distances"] is None) == (distances is None):
            raise ArgumentError(
                "Expected `distances` exactly when the state was saved without them "
                f"(state_dict(distances=False)); the state has "
                f"{'none' if state['distances'] is None else 'its own'} and "
                f"{'none were' if distances is None else 'distances were'} given."
            )
        distances = as_distance_matrix(state["distances"] if distances is None else distances)
        k = distances.shape[0]
        names = self._check_names(state["names"], k)
        if not isinstance(state["ope"], torch.Tensor):
            raise ArgumentTypeError(
                f"Expected `ope` as a tensor, got {type(state['ope']).__name__}."
            )
        ope = _ope_matrix(state["ope"], k, "ope")
        stderr = state["ope_stderr"]
        stderr = None if stderr is None else _stderr_matrix(stderr, ope)
        history = self._check_history(state["history"], k)
        for key in ("fitted", "dirty"):
            if not isinstance(state[key], (bool, np.bool_)):
                raise ArgumentTypeError(
                    f"Expected `{key}` to be a bool, got {type(state[key]).__name__}."
                )
        generator = torch.Generator()
        try:
            generator.set_state(state["rng"])
        except (TypeError, RuntimeError, ValueError) as err:
            raise ArgumentError(f"Expected `rng` to be a torch.Generator state: {err}") from None
        obs = PolicyObservations.empty(k, ope=ope, ope_stderr=stderr)
        for i, v in history:
            obs.add_return(i, v)
        support = _check_support(config, saved_support, k, bool(obs.num_sources))
        kernel = self._kernel if config.kernel == CUSTOM_KERNEL else None
        model = make_model(
            config, distances, num_ope_sources=obs.num_sources, support=support, kernel=kernel
        )
        _load_model_state(model, state["model"], config, k, with_distances=state["distances"])
        # All checked: assign.
        self._config = config
        self._support = support
        self._distances = distances
        self._names = names
        self._obs = obs
        self._history = history
        self._model = model
        self._fitted = bool(state["fitted"])
        self._dirty = bool(state["dirty"])
        self._generator = generator
        self._acquisition = make_acquisition(config, generator)
        self._posterior = None

    @staticmethod
    def _check_history(history, k: int) -> list[tuple[int, float]]:
        """The observation log of a state (version 2: two tensors; version 1: pairs)."""
        if isinstance(history, dict):
            policy, value = history.get("policy"), history.get("value")
            if not isinstance(policy, torch.Tensor) or not isinstance(value, torch.Tensor):
                raise ArgumentTypeError("Expected `history` as tensors 'policy' and 'value'.")
            if policy.ndim != 1 or policy.shape != value.shape or policy.is_floating_point():
                raise ArgumentError(
                    "Expected `history` with 1-d integer 'policy' and 'value' of one length, "
                    f"got shapes {tuple(policy.shape)} and {tuple(value.shape)}."
                )
            pairs = list(zip(policy.tolist(), value.double().tolist(), strict=True))
        elif isinstance(history, (list, tuple)):
            pairs = []
            for entry in history:
                if not isinstance(entry, (list, tuple)) or len(entry) != 2:
                    raise ArgumentError(
                        f"Expected `history` entries (policy, return), got {entry!r}."
                    )
                pairs.append(tuple(entry))
        else:
            raise ArgumentTypeError(
                f"Expected `history` as a dict of tensors, got {type(history)}."
            )
        out = []
        for j, (i, v) in enumerate(pairs):
            if isinstance(i, (bool, np.bool_)) or not isinstance(i, numbers.Integral):
                raise ArgumentTypeError(
                    f"Expected an int policy in `history` entry {j}, got {i!r}."
                )
            if not 0 <= int(i) < k:
                raise ArgumentError(
                    f"Expected `history` policies in [0, {k}), got {i} in entry {j}."
                )
            try:
                out.append((int(i), _check_return(v, int(i))))
            except (TypeError, ValueError) as err:
                raise type(err)(f"Bad return in `history` entry {j}: {err}") from None
        return out
