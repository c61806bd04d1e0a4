"""Reading transitions and running the evaluated policies for FQE (private helper).

Everything here runs once per :meth:`torchrl_aops.offline.fqe.FQE.fit`: it turns a
replay buffer or TensorDict into flat tensors, finds the initial states, works
out the action space, and precomputes what each (fixed) policy does on the
next states and initial states, so that the training loop never calls a policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from ..errors import ArgumentTypeError, DataError, TooLittleDataError

ActionSpace = Literal["auto", "continuous", "categorical", "one-hot"]

__all__ = [
    "ActionSpace",
    "PolicyActions",
    "Transitions",
    "as_transitions",
    "find_initial_states",
    "infer_action_space",
    "policy_actions",
]


def _next(key: NestedKey) -> tuple:
    key = unravel_key(key)
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def _keys_present(td: TensorDictBase) -> list:
    return sorted((k for k in td.keys(include_nested=True, leaves_only=True)), key=lambda k: str(k))


def _get(td: TensorDictBase, key: NestedKey, what: str, hint: str = "") -> torch.Tensor:
    key = unravel_key(key)
    if key not in td.keys(include_nested=True):
        raise DataError(
            f"Expected the transitions to hold the {what} under key {key!r}, but it is missing; "
            f"keys present: {_keys_present(td)}.{hint} Map your keys with "
            "`fqe.set_keys(observation=..., action=..., reward=..., terminated=...)`."
        )
    return td.get(key)


@dataclass
class Transitions:
    """Flat transition tensors (N transitions)."""

    td: TensorDictBase  # (N,), the data the policies read
    obs: torch.Tensor  # (N, obs_dim) float
    next_obs: torch.Tensor  # (N, obs_dim) float
    action: torch.Tensor  # (N, *action_shape) as stored
    reward: torch.Tensor  # (N,) float
    terminated: torch.Tensor  # (N,) bool


# The least data an off-policy estimate is fitted on (FQE's critics, the model's ensemble):
# below it the call is refused; below FEW_TRANSITIONS the report warns that the estimates
# (and their error bars) rest on little data. docs/security.md states both.
MIN_TRANSITIONS = 32
FEW_TRANSITIONS = 1000


def count_transitions(data) -> int:
    """The number of transitions in a replay buffer or a TensorDict (0 for no batch dim)."""
    from torchrl.data import ReplayBuffer

    if isinstance(data, ReplayBuffer):
        return len(data)
    if isinstance(data, TensorDictBase):
        return int(data.numel()) if data.batch_dims else 0
    raise ArgumentTypeError(
        "Expected `data` to be a torchrl ReplayBuffer or a TensorDict of transitions, "
        f"got {type(data).__name__}."
    )


def check_transitions(n: int, what: str = "an off-policy estimate") -> int:
    """Refuse fewer than :data:`MIN_TRANSITIONS` transitions, saying how many of each."""
    if 0 < n < MIN_TRANSITIONS:
        raise TooLittleDataError(
            f"Expected at least {MIN_TRANSITIONS} transitions in `data` for {what}, got {n}: "
            "an estimate fitted on so few is noise with a confident error bar; collect more "
            "data."
        )
    return n


def as_transitions(data, keys) -> Transitions:
    """Read `data` (a TorchRL replay buffer or a TensorDict) into flat tensors."""
    from torchrl.data import ReplayBuffer

    if isinstance(data, ReplayBuffer):
        if len(data) == 0:
            raise DataError(
                "Expected a non-empty replay buffer, got one with 0 transitions; "
                "`extend` it with collected data before calling `fit`."
            )
        td = data[:]
        if not isinstance(td, TensorDictBase):
            raise ArgumentTypeError(
                "Expected a replay buffer whose storage returns TensorDicts (e.g. "
                f"LazyTensorStorage or LazyMemmapStorage), got items of type {type(td).__name__}."
            )
    elif isinstance(data, TensorDictBase):
        td = data
    else:
        raise ArgumentTypeError(
            "Expected `data` to be a torchrl ReplayBuffer or a TensorDict of transitions, "
            f"got {type(data).__name__}."
        )
    if td.batch_dims == 0:
        raise DataError(
            "Expected a TensorDict of transitions with a batch dimension, got batch_size=[]."
        )
    if td.batch_dims > 1:
        td = td.reshape(-1)
    n = td.shape[0]
    if n == 0:
        raise DataError(
            "Expected at least one transition, got an empty TensorDict (batch_size=[0])."
        )
    check_transitions(n)
    obs = _get(td, keys.observation, "observation")
    next_obs = _get(td, _next(keys.observation), "next observation")
    action = _get(td, keys.action, "action")
    reward = _get(td, _next(keys.reward), "reward")
    term_key = _next(keys.terminated)
    if unravel_key(term_key) not in td.keys(include_nested=True):
        hint = ""
        if _next(keys.done) in td.keys(include_nested=True):
            hint = (
                f" A {_next(keys.done)!r} entry exists: if your data has no truncation, "
                f"`fqe.set_keys(terminated={keys.done!r})` uses it (FQE bootstraps through "
                "truncations, so it needs `terminated`, not `done`)."
            )
        _get(td, term_key, "termination flag", hint)
    terminated = td.get(term_key)
    for name, t in (("reward", reward), ("terminated", terminated)):
        if t.numel() != n:
            raise DataError(
                f"Expected one `{name}` per transition ({n}), got a tensor of shape "
                f"{tuple(t.shape)}."
            )
    obs = obs.reshape(n, -1).float()
    next_obs = next_obs.reshape(n, -1).float()
    if obs.shape != next_obs.shape:
        raise DataError(
            f"Expected observation and next observation of the same shape, got {tuple(obs.shape)} "
            f"and {tuple(next_obs.shape)}."
        )
    reward = reward.reshape(n).float()
    if not torch.isfinite(reward).all():
        bad = int((~torch.isfinite(reward)).sum())
        raise DataError(
            f"Expected finite rewards in `data`, got {bad} non-finite values; drop those "
            "transitions."
        )
    finite = torch.isfinite(obs).all(-1) & torch.isfinite(next_obs).all(-1)
    if not finite.all():
        raise DataError(
            f"Expected finite observations in `data`, got nan or inf in {int((~finite).sum())} "
            f"of {n} transitions; drop those transitions."
        )
    return Transitions(td, obs, next_obs, action, reward, terminated.reshape(n).bool())


def find_initial_states(trans: Transitions, keys, initial_states) -> tuple[TensorDictBase, str]:
    """The TensorDict of initial states (root-level entries) and where it came from."""
    td = trans.td
    if initial_states is not None:
        if isinstance(initial_states, torch.Tensor):
            initial_states = TensorDict(
                {keys.observation: initial_states}, batch_size=initial_states.shape[:1]
            )
        if not isinstance(initial_states, TensorDictBase):
            raise ArgumentTypeError(
                "Expected `initial_states` to be a TensorDict (or a tensor of observations), "
                f"got {type(initial_states).__name__}."
            )
        if initial_states.batch_dims > 1:
            initial_states = initial_states.reshape(-1)
        if initial_states.batch_dims == 0 or initial_states.shape[0] == 0:
            raise DataError(
                f"Expected `initial_states` with at least one state, got batch_size="
                f"{list(initial_states.batch_size)}."
            )
        _get(initial_states, keys.observation, "observation of the initial states")
        return initial_states, "initial_states="
    candidates = [
        (keys.is_init, lambda t: t.bool()),
        (keys.step_count, lambda t: t == 0),
        (("collector", "step_count"), lambda t: t == 0),
    ]
    tried = []
    for key, to_mask in candidates:
        key = unravel_key(key)
        tried.append(key)
        if key in td.keys(include_nested=True):
            mask = to_mask(td.get(key)).reshape(td.shape[0], -1).any(-1)
            if mask.any():
                return td[mask].exclude("next"), repr(key)
    raise DataError(
        "Could not find the initial states FQE estimates the value of. Pass "
        "`fit(..., initial_states=td)`, or store episode starts in the data: an "
        f"{tried[0]!r} entry (torchrl InitTracker), a {tried[1]!r} entry equal to 0 "
        f"(torchrl StepCounter) or {tried[2]!r} equal to 0. Tried {tried}; keys present: "
        f"{_keys_present(td)}."
    )


def _spec_of(policy, key):
    from torchrl.data import Composite

    spec = getattr(policy, "spec", None)
    if isinstance(spec, Composite):
        try:
            return spec[key]
        except KeyError:
            return None
    return spec


def infer_action_space(
    action: torch.Tensor, policies: Sequence, key, action_space: ActionSpace, num_actions
) -> tuple[str, int | None]:
    """`(kind, num_actions)` with kind one of continuous / categorical / one-hot."""
    from torchrl.data import Categorical, OneHot

    kind, n = action_space, num_actions
    if kind == "auto":
        for p in policies:
            spec = _spec_of(p, key)
            if isinstance(spec, OneHot):
                kind, n = "one-hot", n or spec.n
                break
            if isinstance(spec, Categorical):
                kind, n = "categorical", n or spec.n
                break
    if kind == "auto":
        if action.dtype == torch.bool:
            kind = "one-hot"
        elif action.is_floating_point():
            kind = "continuous"
        elif (
            action.dim() >= 2
            and action.shape[-1] > 1
            and bool(((action == 0) | (action == 1)).all() and (action.sum(-1) == 1).all())
        ):
            kind = "one-hot"
        else:
            kind = "categorical"
    if kind not in ("continuous", "categorical", "one-hot"):
        raise DataError(
            "Expected `action_space` in ('auto', 'continuous', 'categorical', 'one-hot'), "
            f"got {action_space!r}."
        )
    if kind == "one-hot":
        if action.dim() < 2:
            raise DataError(
                "Expected one-hot dataset actions of shape (N, num_actions), as the policies "
                f"write them, got shape {tuple(action.shape)}; convert the data with "
                "`torchrl_aops.workflow.datasets.conform_actions(data, policies=policies)` "
                "(the torchrl-aops CLI does it when it reads --dataset)."
            )
        n = n or action.shape[-1]
        if action.shape[-1] != n:
            raise DataError(
                f"Expected one-hot dataset actions with {n} entries, got shape "
                f"{tuple(action.shape)}; integer actions of shape (N, 1) convert with "
                "`torchrl_aops.workflow.datasets.conform_actions(data, policies=policies)`."
            )
    elif kind == "categorical":
        if action.is_floating_point():
            action = action.round()
        n = n or int(action.max()) + 1
    return kind, n


def action_index(action: torch.Tensor, kind: str, n: int | None, what: str) -> torch.Tensor:
    """Dataset/policy discrete actions as `(N,)` long indices in `[0, n)`."""
    assert n is not None  # `infer_action_space` counts the actions of every discrete kind
    if kind == "one-hot":
        action = action.long() if action.dtype == torch.bool else action  # argmax needs numbers
        idx = action.reshape(action.shape[0], -1, n).argmax(-1).reshape(action.shape[0], -1)
    else:
        idx = action.reshape(action.shape[0], -1).round().long()
    if idx.shape[1] != 1:
        raise DataError(
            f"Expected one discrete action per transition in {what}, got shape "
            f"{tuple(action.shape)} (multi-discrete actions are not supported)."
        )
    idx = idx[:, 0]
    if (idx < 0).any() or (idx >= n).any():
        raise DataError(
            f"Expected discrete actions in [0, {n}) in {what}, got values in "
            f"[{int(idx.min())}, {int(idx.max())}]; pass `num_actions=` to FQE."
        )
    return idx


@dataclass
class PolicyActions:
    """What one policy does on a set of states.

    Continuous: `samples` `(N, M, action_dim)`. Discrete: `probs` `(N, A)`.
    """

    samples: torch.Tensor | None = None
    probs: torch.Tensor | None = None
    exact: bool = True


def _policy_device(policy) -> torch.device | None:
    for p in policy.parameters() if hasattr(policy, "parameters") else ():
        return p.device
    return None


def _call(policy, td: TensorDictBase, index: int, key) -> TensorDictBase:
    in_keys = getattr(policy, "in_keys", None)
    x = td.select(*in_keys, strict=False) if in_keys else td.copy()
    dev = _policy_device(policy)
    if dev is not None:
        x = x.to(dev)
    try:
        out = policy(x)
    except KeyError as err:
        raise DataError(
            f"Policy {index} could not run on the transitions: {err}. Keys present: "
            f"{_keys_present(td)}."
        ) from err
    if not isinstance(out, TensorDictBase):
        out = x
    if unravel_key(key) not in out.keys(include_nested=True):
        raise DataError(
            f"Expected policy {index} to write the action under {key!r}, but its output "
            f"has keys {_keys_present(out)}."
        )
    return out


def _probs_of(policy, out: TensorDictBase, n: int) -> torch.Tensor | None:
    if hasattr(policy, "get_dist"):
        try:
            probs = getattr(policy.get_dist(out.copy()), "probs", None)
        except Exception:  # noqa: BLE001 - any failure means "no usable distribution"
            probs = None
        if isinstance(probs, torch.Tensor) and probs.shape[-1] == n:
            return probs.reshape(-1, n)
    for name in ("probs", "logits"):
        if name in out.keys() and out.get(name).shape[-1] == n:
            t = out.get(name).reshape(-1, n).float()
            return t if name == "probs" else torch.softmax(t, -1)
    return None


def policy_actions(
    policy,
    index: int,
    td: TensorDictBase,
    *,
    key,
    kind: str,
    num_actions: int | None,
    data_action_shape: torch.Size,
    stochastic: bool,
    num_samples: int,
    seed: int,
    chunk_size: int = 65536,
) -> PolicyActions:
    """Run `policy` on every state of `td` (no gradient), in chunks.

    Deterministic policies run once under DETERMINISTIC exploration. Stochastic
    ones run under RANDOM: discrete ones give their exact action
    probabilities when the policy exposes them (`get_dist(...).probs`, or a
    `probs` / `logits` entry), otherwise `num_samples` draws; continuous ones
    give `num_samples` draws. Sampling is seeded by `seed` only, so a policy's
    draws do not depend on its position in the list.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    et = ExplorationType.RANDOM if stochastic else ExplorationType.DETERMINISTIC
    n_states = td.shape[0]
    samples, probs, exact = [], [], True
    dev = _policy_device(policy)
    devices = [dev] if dev is not None and dev.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad(), set_exploration_type(et):
        torch.manual_seed(seed)
        for start in range(0, n_states, chunk_size):
            sub = td[start : start + chunk_size]
            reps = num_samples if stochastic else 1
            chunk_samples, chunk_probs = [], None
            for _ in range(reps):
                out = _call(policy, sub, index, key)
                act = out.get(key).detach()
                if act.shape[1:] != data_action_shape:
                    raise DataError(
                        f"Expected policy {index} to output actions of shape "
                        f"{tuple(data_action_shape)} per transition (the dataset's "
                        f"{key!r}), got {tuple(act.shape[1:])}; check the policy's action spec."
                    )
                if kind == "continuous":
                    act = act.reshape(act.shape[0], -1).float()
                    if not torch.isfinite(act).all():
                        raise DataError(
                            f"Expected policy {index} to output finite actions, got "
                            f"{int((~torch.isfinite(act)).any(-1).sum())} states with nan/inf "
                            "actions; fix or drop this policy."
                        )
                    chunk_samples.append(act.cpu())
                    continue
                assert num_actions is not None  # a discrete kind: `infer_action_space` counts it
                if stochastic:
                    chunk_probs = _probs_of(policy, out, num_actions)
                    if chunk_probs is not None:
                        break
                idx = action_index(act, kind, num_actions, f"the actions of policy {index}")
                chunk_samples.append(idx.cpu())
            if kind == "continuous":
                samples.append(torch.stack(chunk_samples, 1))
            else:
                if chunk_probs is None:
                    assert num_actions is not None  # as above
                    exact = exact and not stochastic
                    idx = torch.stack(chunk_samples, 1)  # (n, reps)
                    chunk_probs = torch.nn.functional.one_hot(idx, num_actions).float().mean(1)
                chunk_probs = chunk_probs.detach().float().cpu()
                if not torch.isfinite(chunk_probs).all():
                    raise DataError(
                        f"Expected policy {index} to output finite action probabilities, "
                        "got nan/inf; fix or drop this policy."
                    )
                probs.append(chunk_probs)
    if kind == "continuous":
        return PolicyActions(samples=torch.cat(samples, 0), exact=not stochastic)
    return PolicyActions(probs=torch.cat(probs, 0), exact=exact)
