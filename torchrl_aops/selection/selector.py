"""`ActivePolicySelector`: which policy to roll out next, and which one to deploy."""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import torch
from gpytorch.kernels import Kernel

from ..errors import ArgumentError, ArgumentTypeError
from . import _checks, _coerce
from . import _selector_state as _state
from . import acquisition as acq
from ._coerce import MAX_ABS_VALUE as MAX_ABS_VALUE
from ._selector_stats import SelectorStatistics
from .config import ModelName as ModelName  # its 0.1 home
from .config import SelectorConfig, make_acquisition, make_model
from .distances import action_distances, as_distance_matrix
from .influence import ObservationInfluence
from .models.base import PolicyModel
from .observations import PolicyObservations
from .posterior import PolicyPosterior, _regret, _share_best

__all__ = ["ActivePolicySelector"]

# The joint samples kept between reads of one posterior, at most (64 MB of float64: 4096 samples
# of 2048 candidates); a larger draw is made again from its seed when read.
_KEEP_SAMPLES = 4096 * 2048


class ActivePolicySelector(SelectorStatistics):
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
        config, kernel = _coerce.resolve_config(config, overrides)
        support = _coerce.check_support(config, ope_support, k, ope is not None)
        ope_t = None if ope is None else _coerce.ope_matrix(ope, k, "ope")
        stderr_t = None if ope_stderr is None else _coerce.stderr_matrix(ope_stderr, ope_t)
        self._names = _coerce.check_names(names, k)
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
        self._ope_changed = False  # an estimate set after the last fit: refit at once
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
        value = _coerce.return_of(value, k)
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
                checked.append((k, _coerce.return_of(v, k)))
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
        elif self._ope_changed or len(self._history) <= 10 or len(self._history) % every == 0:
            self._model.fit(self._obs, max_iter=self._config.refit_max_iter)
        self._fitted = True
        self._ope_changed = False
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
        row = _coerce.distance_row(distances, k)
        col, err_col = _coerce.new_ope_column(self._obs, ope, ope_stderr)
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

    def set_ope(self, policy: int | str, ope, *, ope_stderr=None) -> None:
        """Give `policy` its OPE estimate(s) after it was added without them (an estimate
        that trained in the background); the next posterior refits the model with them.

        Args:
            policy: its index or name.
            ope: `(M,)` estimates, one per source of the selector (nan: still none).
            ope_stderr: their known standard errors, if the selector has them.

        Raises:
            ValueError: unknown policy, a selector without OPE, or bad values; nothing is
                changed.
        """
        k = self.index(policy)
        if ope is None:
            raise ArgumentError("Expected `ope` (the policy's estimates), got None.")
        col, err_col = _coerce.new_ope_column(self._obs, ope, ope_stderr)
        self._obs.ope[:, k] = col
        if err_col is not None and self._obs.ope_stderr is not None:
            self._obs.ope_stderr[:, k] = err_col
        self._dirty = self._ope_changed = True
        self._posterior = None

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
        config = {k: v for k, v in c.to_dict().items() if k in _state.STATE_CONFIG_FIELDS}
        return {
            "version": _state.STATE_VERSION,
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
                if distances or not _state.is_distance_buffer(n)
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
        restored = _state.restore(state, distances, self._kernel)
        # All checked: assign.
        self._config = restored.config
        self._support = restored.support
        self._distances = restored.distances
        self._names = restored.names
        self._obs = restored.obs
        self._history = restored.history
        self._model = restored.model
        self._fitted = restored.fitted
        self._dirty = restored.dirty
        self._generator = restored.generator
        self._acquisition = make_acquisition(restored.config, restored.generator)
        self._posterior = None
