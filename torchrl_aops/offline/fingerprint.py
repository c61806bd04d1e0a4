"""Policy fingerprints: the actions candidate policies take on a fixed set of offline states.

:class:`PolicyFingerprint` draws `S` states from the offline data once
(:meth:`~PolicyFingerprint.fit`), runs every candidate policy on them and
returns their actions, `(K, S, *action_shape)`; :meth:`~PolicyFingerprint.distances`
turns those into the `(K, K)` distance matrix the A-OPS kernel is built on.

It is a :class:`torchrl.envs.transforms.Transform`, so the same object can be
appended to a replay buffer or an environment, where it writes every
policy's action on each sampled (or visited) state under ``"fingerprint"``.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any, Literal, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.transforms import Transform

from ..errors import ArgumentError, ArgumentTypeError, NotFoundError
from ..selection.distances import Metric, action_distances
from .weights import policy_weights_hash

__all__ = ["FingerprintCacheInfo", "PolicyFingerprint", "parameter_hash"]

Strategy = Literal["uniform", "episode_starts"]
Normalize = bool | Literal["std", "range"]


class FingerprintCacheInfo(NamedTuple):
    """Counters of the per-policy action cache (as :func:`functools.lru_cache` reports)."""

    hits: int
    misses: int
    size: int


class _MissingKeyError(NotFoundError):
    """A key missing from the data (a `KeyError` printed without quotes)."""


def parameter_hash(module: torch.nn.Module) -> str:
    """Deprecated: use :func:`torchrl_aops.offline.weights.policy_weights_hash` (goes in 0.3)."""
    warnings.warn(
        "`parameter_hash` is deprecated; use `torchrl_aops.offline.weights.policy_weights_hash`.",
        DeprecationWarning,
        stacklevel=2,
    )
    return policy_weights_hash(module)


def _stored_data(data) -> TensorDictBase:
    """Everything a replay buffer (or a TensorDict) holds, without running its transforms."""
    if isinstance(data, TensorDictBase):
        return data.reshape(-1) if data.batch_dims != 1 else data
    storage = getattr(data, "storage", None)
    if storage is None or not hasattr(data, "sample"):
        raise ArgumentTypeError(
            "Expected `data` to be a torchrl ReplayBuffer or a TensorDict, "
            f"got {type(data).__name__}."
        )
    n = len(data)
    if n == 0:
        raise ArgumentError(
            "Expected a non-empty replay buffer, got one with 0 transitions; "
            "extend it with data before calling fit()."
        )
    out = storage[:n]
    if isinstance(out, list) and out and all(isinstance(x, TensorDictBase) for x in out):
        out = torch.stack(out)
    if not isinstance(out, TensorDictBase):
        raise ArgumentTypeError(
            f"Expected the replay buffer to store TensorDicts, got {type(out).__name__}."
        )
    return out.reshape(-1)


class PolicyFingerprint(Transform):
    """Actions of K policies on a fixed, seeded subset of the offline states.

    The paper's policy distance is the mean over those states of the Euclidean
    distance between actions (continuous) or of the indicator that they
    differ (Hamming, discrete); :meth:`distances` computes it with
    :func:`~torchrl_aops.selection.distances.action_distances`, optionally dividing each
    action dimension by the dataset's action std or range first.

    Policies run under ``set_exploration_type(ExplorationType.DETERMINISTIC)``
    and ``torch.no_grad()`` on batches of `batch_size` states. The actions of
    each policy on the fitted states are cached under a hash of its class,
    structure and weights
    (:func:`~torchrl_aops.offline.weights.policy_weights_hash`), so fingerprinting one new
    checkpoint next to `K` known ones runs one policy, not `K + 1`
    (:meth:`cache_info`). Refitting clears the cache.

    As a transform (``rb.append_transform(fp)``, inside a ``Compose``, or in a
    ``TransformedEnv``), it runs the policies given as ``policies=`` on each
    sampled or visited state and writes their actions under ``out_key``,
    shape `(*batch, K, *action_shape)`. Called on a list of policies it
    returns their actions on the fitted states instead.

    Args:
        num_states: `S`, the number of states to keep (all of them if the data
            holds fewer).
        seed: seeds the choice of states.
        strategy: ``"uniform"`` draws states uniformly without replacement;
            ``"episode_starts"`` draws among the first state of each episode
            (found from ``"is_init"``, else ``"step_count" == 0``, else the
            state after each ``("next", "done")``).
        observation_key: key (or keys) the policies read; kept for the states.
        action_key: key the policies write.
        out_key: key the transform writes.
        policies: the policies the transform runs on sampled states.
        batch_size: states per policy call.
        metric: distance for :meth:`distances` (``"auto"``: Hamming for
            integer actions, else Euclidean).
        normalize: ``False``; ``True`` or ``"std"`` divides each continuous
            action dimension by the std of the dataset's ``action_key``;
            ``"range"`` by its max minus min.
        num_samples: samples per state in :meth:`distribution_distances`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> data = TensorDict(observation=torch.randn(50, 3), batch_size=[50])
        >>> def linear():
        ...     return TensorDictModule(torch.nn.Linear(3, 2), ["observation"], ["action"])
        >>> policies = [linear() for _ in range(4)]
        >>> fp = PolicyFingerprint(num_states=10, seed=0).fit(data)
        >>> actions = fp(policies)
        >>> actions.shape
        torch.Size([4, 10, 2])
        >>> fp.distances(actions).shape
        torch.Size([4, 4])
        >>> _ = fp(policies[:2] + [linear()])  # one new checkpoint: one new row
        >>> fp.cache_info()
        FingerprintCacheInfo(hits=2, misses=5, size=5)
    """

    def __init__(
        self,
        num_states: int = 1000,
        *,
        seed: int = 0,
        strategy: Strategy = "uniform",
        observation_key: str | tuple[str, ...] | Sequence = "observation",
        action_key: str | tuple[str, ...] = "action",
        out_key: str | tuple[str, ...] = "fingerprint",
        policies: Sequence[TensorDictModuleBase] | None = None,
        batch_size: int = 1024,
        metric: Metric = "auto",
        normalize: Normalize = False,
        num_samples: int = 64,
    ) -> None:
        if isinstance(num_states, bool) or not isinstance(num_states, int) or num_states < 1:
            raise ArgumentError(f"Expected `num_states` to be a positive int, got {num_states!r}.")
        if strategy not in ("uniform", "episode_starts"):
            raise ArgumentError(
                f"Expected `strategy` in ('uniform', 'episode_starts'), got {strategy!r}."
            )
        if normalize not in (False, True, "std", "range"):
            raise ArgumentError(
                f"Expected `normalize` in (False, True, 'std', 'range'), got {normalize!r}."
            )
        if metric not in ("auto", "euclidean", "hamming"):
            raise ArgumentError(
                f"Expected `metric` in ('auto', 'euclidean', 'hamming'), got {metric!r}."
            )
        if batch_size < 1 or num_samples < 1:
            raise ArgumentError(
                "Expected positive `batch_size` and `num_samples`, "
                f"got {batch_size} and {num_samples}."
            )
        in_keys = (
            [observation_key]
            if isinstance(observation_key, (str, tuple))
            else list(observation_key)
        )
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.num_states = num_states
        self.seed = seed
        self.strategy = strategy
        self.action_key = action_key
        self.batch_size = batch_size
        self.metric = metric
        self.normalize = "std" if normalize is True else normalize
        self.num_samples = num_samples
        self.states: TensorDictBase | None = None
        self.indices: torch.Tensor | None = None
        self.action_scale: torch.Tensor | None = None
        self.__dict__["_policies"] = list(policies) if policies is not None else None
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._hits = 0
        self._misses = 0

    # ------------------------------------------------------------------ fitting
    def fit(self, data) -> PolicyFingerprint:
        """Draw and keep the state subset (and the action scale) from a replay buffer or TensorDict.

        The buffer's storage is read directly, so transforms appended to it
        (this one included) do not run.

        Returns:
            ``self``.

        Raises:
            ValueError: empty data, or no episode start found.
            KeyError: an observation key (or, with ``normalize``, the action
                key) is missing from the data.
        """
        td = _stored_data(data)
        n = td.shape[0]
        if n == 0:
            raise ArgumentError(
                "Expected non-empty data, got 0 transitions; collect data before fit()."
            )
        keys = set(td.keys(True, True))
        for key in self.in_keys:
            if key not in keys:
                raise _MissingKeyError(
                    f"Expected observation key {key!r} in the data, "
                    f"got keys {sorted(map(str, keys))}; "
                    "pass observation_key= to PolicyFingerprint."
                )
        candidates = torch.arange(n)
        if self.strategy == "episode_starts":
            candidates = self._episode_starts(td, keys)
        gen = torch.Generator().manual_seed(self.seed)
        pick = torch.randperm(candidates.numel(), generator=gen)[: self.num_states]
        self.indices = candidates[pick].sort().values
        self.states = td[self.indices].select(*self.in_keys).clone()
        self.action_scale = self._scale(td, keys) if self.normalize else None
        self.cache_clear()
        return self

    def _episode_starts(self, td: TensorDictBase, keys: set) -> torch.Tensor:
        n = td.shape[0]
        if "is_init" in keys:
            mask = td.get("is_init").reshape(n, -1).any(-1)
        elif "step_count" in keys:
            mask = td.get("step_count").reshape(n, -1).eq(0).any(-1)
        elif ("next", "done") in keys:
            done = td.get(("next", "done")).reshape(n, -1).any(-1)
            mask = torch.cat([torch.ones(1, dtype=torch.bool), done[:-1]])
        else:
            raise _MissingKeyError(
                "Expected 'is_init', 'step_count' or ('next', 'done') in the data to find episode "
                "starts, got none of them; use strategy='uniform' or add an InitTracker."
            )
        starts = mask.nonzero().flatten()
        if starts.numel() == 0:
            raise ArgumentError(
                "Expected at least one episode start in the data, got none; use strategy='uniform'."
            )
        return starts

    def _scale(self, td: TensorDictBase, keys: set) -> torch.Tensor | None:
        if self.action_key not in keys:
            raise _MissingKeyError(
                f"Expected action key {self.action_key!r} in the data for normalize="
                f"{self.normalize!r}, got keys {sorted(map(str, keys))}; pass action_key=."
            )
        a = td.get(self.action_key)
        if not a.is_floating_point():
            return None  # discrete actions: Hamming needs no scale
        a = a.reshape(a.shape[0], -1).double()
        sc = a.std(0) if self.normalize == "std" else a.amax(0) - a.amin(0)
        return torch.where(sc > 0, sc, torch.ones_like(sc))

    # ---------------------------------------------------------------- policies
    def _check_fitted(self) -> TensorDictBase:
        if self.states is None:
            raise ArgumentError(
                "PolicyFingerprint has no states yet; call fit(replay_buffer) before "
                "fingerprinting policies."
            )
        return self.states

    def _run(self, policy, states: TensorDictBase, index: int) -> torch.Tensor:
        """One policy's actions on `states` (1-d batch), batched, deterministic."""
        outs = []
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for i in range(0, states.shape[0], self.batch_size):
                out = policy(states[i : i + self.batch_size].clone())
                if not isinstance(out, TensorDictBase) or self.action_key not in out.keys(True):
                    raise _MissingKeyError(
                        f"Expected policy {index} to write {self.action_key!r} into its input "
                        f"TensorDict, got {type(out).__name__} without it; pass action_key=."
                    )
                outs.append(out.get(self.action_key))
        a = torch.cat(outs, 0)
        if a.is_floating_point() and not bool(torch.isfinite(a).all()):
            bad = int((~torch.isfinite(a)).reshape(a.shape[0], -1).any(-1).sum())
            raise ArgumentError(
                f"Expected finite actions, got nan or inf from policy {index} "
                f"({type(policy).__name__}) on {bad} of {a.shape[0]} states; "
                "check that policy's weights."
            )
        return a

    def _check_policies(self, policies) -> list:
        if isinstance(policies, torch.nn.Module):
            raise ArgumentTypeError(
                "Expected a list of policy modules, got a single "
                f"{type(policies).__name__}; wrap it in a list."
            )
        policies = list(policies)
        if not policies:
            raise ArgumentError("Expected at least one policy, got an empty list.")
        for i, p in enumerate(policies):
            if not callable(p):
                raise ArgumentTypeError(
                    f"Expected policy {i} to be a TorchRL policy module, got {type(p).__name__}."
                )
        return policies

    def actions(self, policies: Sequence[TensorDictModuleBase]) -> torch.Tensor:
        """Actions of each policy on the fitted states, `(K, S, *action_shape)` (cached)."""
        states = self._check_fitted()
        rows = []
        for i, p in enumerate(self._check_policies(policies)):
            key = policy_weights_hash(p) if isinstance(p, torch.nn.Module) else None
            if key is not None and key in self._cache:
                self._hits += 1
                self._cache.move_to_end(key)
                rows.append(self._cache[key])
                continue
            self._misses += 1
            row = self._run(p, states, i)
            if key is not None:
                self._cache[key] = row
            rows.append(row)
        shapes = {tuple(r.shape) for r in rows}
        if len(shapes) > 1:
            raise ArgumentError(
                f"Expected every policy's actions to share one shape, got {sorted(shapes)}."
            )
        return torch.stack(rows, 0)

    def cache_info(self) -> FingerprintCacheInfo:
        """Hits, misses and size of the per-policy action cache."""
        return FingerprintCacheInfo(self._hits, self._misses, len(self._cache))

    def cache_clear(self) -> None:
        """Forget cached actions and reset the counters."""
        self._cache.clear()
        self._hits = self._misses = 0

    def set_policies(self, policies: Sequence[TensorDictModuleBase] | None) -> PolicyFingerprint:
        """Set the policies the transform runs on sampled states; returns ``self``."""
        self.__dict__["_policies"] = None if policies is None else self._check_policies(policies)
        return self

    @property
    def policies(self) -> list | None:
        """The policies the transform runs (not registered as submodules, not in the state dict)."""
        return self.__dict__.get("_policies")

    # --------------------------------------------------------------- distances
    def distances(self, actions: torch.Tensor, *, metric: Metric | None = None) -> torch.Tensor:
        """`(K, K)` mean distance between policies' actions (what ``ActivePolicySelector`` takes).

        Args:
            actions: `(K, S, *action_shape)`, as returned by calling the fingerprint.
            metric: overrides the constructor's ``metric``.

        Returns:
            A symmetric float64 `(K, K)` tensor with a zero diagonal; continuous
            actions are divided per dimension by ``action_scale`` when fitted
            with ``normalize``.
        """
        m = self.metric if metric is None else metric
        scale = self.action_scale
        if (
            scale is not None
            and isinstance(actions, torch.Tensor)
            and not actions.is_floating_point()
        ):
            scale = None
        return action_distances(actions, metric=m, scale=scale)

    def distribution_distances(self, policies: Sequence[TensorDictModuleBase]) -> torch.Tensor:
        """`(K, K)` mean distance between stochastic policies' action distributions.

        Continuous: the 2-Wasserstein distance between the policies' action
        distributions on each state, averaged over states. It treats action
        dimensions as independent (exact for the diagonal Gaussian and
        TanhNormal actors TorchRL builds: for product measures W2² is the sum
        over dimensions of the 1-d W2², and a 1-d W2 is the L2 distance
        between quantile functions), estimated from ``num_samples`` sorted
        samples per state drawn with the same random numbers for every policy.
        For two diagonal Gaussians it is ``sqrt(|mu1 - mu2|² + |sigma1 - sigma2|²)``.
        W2 is chosen because it stays in action units and reduces to the
        Euclidean fingerprint distance when both policies are deterministic,
        so one kernel lengthscale fits both; KL would be asymmetric and
        infinite between deterministic policies.

        Discrete: total variation ``0.5 * sum |p - q|`` between the action
        probabilities, averaged over states; it lies in `[0, 1]` and reduces to
        the Hamming distance for deterministic policies.

        Args:
            policies: `K` probabilistic actors exposing ``get_dist(tensordict)``
                (e.g. :class:`torchrl.modules.ProbabilisticActor`).

        Returns:
            A symmetric float64 `(K, K)` tensor with a zero diagonal (actions
            divided by ``action_scale`` first when fitted with ``normalize``).
        """
        states = self._check_fitted()
        feats, discrete = [], None
        for i, p in enumerate(self._check_policies(policies)):
            if not hasattr(p, "get_dist"):
                raise ArgumentTypeError(
                    f"Expected policy {i} to expose get_dist() (a ProbabilisticActor), got "
                    f"{type(p).__name__}; use distances() for deterministic policies."
                )
            chunks = []
            with torch.no_grad(), torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                for j in range(0, states.shape[0], self.batch_size):
                    dist = p.get_dist(states[j : j + self.batch_size].clone())
                    probs = getattr(dist, "probs", None)
                    is_disc = probs is not None and not dist.has_rsample
                    if probs is not None and is_disc:
                        chunks.append(probs.reshape(probs.shape[0], -1).double())
                    else:
                        x = dist.sample((self.num_samples,))  # (M, B, *action_shape)
                        x = x.reshape(self.num_samples, x.shape[1], -1).double()
                        if self.action_scale is not None:
                            x = x / self.action_scale
                        chunks.append(x.sort(0).values.permute(1, 2, 0))  # (B, D, M)
                    discrete = is_disc if discrete is None else discrete
            f = torch.cat(chunks, 0)
            if not bool(torch.isfinite(f).all()):
                raise ArgumentError(
                    f"Expected finite action distributions, got nan or inf from policy {i}; "
                    "check that policy's weights."
                )
            feats.append(f)
        k = len(feats)
        out = torch.zeros(k, k, dtype=torch.float64)
        for i in range(k):
            for j in range(i + 1, k):
                if discrete:
                    d = 0.5 * (feats[i] - feats[j]).abs().sum(-1)
                else:
                    d = (feats[i] - feats[j]).pow(2).mean(-1).sum(-1).sqrt()
                out[i, j] = out[j, i] = d.mean()
        return out

    # ------------------------------------------------------------- transform
    def _fingerprint_batch(self, td: TensorDictBase) -> torch.Tensor:
        """`(*td.batch_size, K, *action_shape)` actions of the transform's policies on `td`."""
        policies = self.policies
        if not policies:
            raise ArgumentError(
                "PolicyFingerprint used as a transform needs policies; pass policies= or call "
                "set_policies() first."
            )
        for key in self.in_keys:
            if key not in td.keys(True):
                raise _MissingKeyError(
                    f"Expected observation key {key!r} in the TensorDict, got keys "
                    f"{sorted(map(str, td.keys(True, True)))}; pass observation_key=."
                )
        batch = td.batch_size
        flat = td.select(*self.in_keys).reshape(-1)
        rows = [self._run(p, flat, i) for i, p in enumerate(policies)]
        a = torch.stack(rows, 1)  # (B, K, *action_shape)
        return a.reshape(*batch, *a.shape[1:])

    def forward(self, tensordict: Any = None, /, **kwargs):
        """Transform a TensorDict, or fingerprint a list of policies.

        On a TensorDict (a replay-buffer sample, ``Compose``), writes the
        transform's policies' actions under ``out_key``; on a list of policies,
        returns :meth:`actions`, `(K, S, *action_shape)`.
        """
        if tensordict is None and kwargs:
            tensordict = TensorDict(kwargs, batch_size=[])
        if isinstance(tensordict, TensorDictBase):
            return tensordict.set(self.out_keys[0], self._fingerprint_batch(tensordict))
        return self.actions(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(self.out_keys[0], self._fingerprint_batch(next_tensordict))

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        policies = self.policies
        if not policies:
            raise ArgumentError(
                "PolicyFingerprint in an environment needs policies; pass policies= first."
            )
        parent = self.parent
        action_spec = parent.full_action_spec[self.action_key]
        nb = len(parent.batch_size)
        spec = action_spec.clone().unsqueeze(nb)
        shape = (*action_spec.shape[:nb], len(policies), *action_spec.shape[nb:])
        observation_spec[self.out_keys[0]] = spec.expand(*shape)
        return observation_spec

    # ------------------------------------------------------------ state dict
    def get_extra_state(self) -> dict[str, Any]:
        return {
            "states": None if self.states is None else self.states.to_dict(),
            "indices": self.indices,
            "action_scale": self.action_scale,
            "config": {
                "num_states": self.num_states,
                "seed": self.seed,
                "strategy": self.strategy,
                "normalize": self.normalize,
            },
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        states = state.get("states")
        if states is not None:
            first = next(iter(TensorDict(states).values(True, True)))
            self.states = TensorDict(states, batch_size=first.shape[:1])
        else:
            self.states = None
        self.indices = state.get("indices")
        self.action_scale = state.get("action_scale")
        self.cache_clear()

    def __repr__(self) -> str:
        s = "unfitted" if self.states is None else f"S={self.states.shape[0]}"
        return (
            f"{type(self).__name__}(num_states={self.num_states}, strategy={self.strategy!r}, "
            f"in_keys={self.in_keys}, out_key={self.out_keys[0]!r}, {s})"
        )
