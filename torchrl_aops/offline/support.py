"""How far each policy's actions leave the offline data's support, on the fingerprint states.

FQE is fitted on the dataset's own actions; for a policy that picks other
actions in the same states, its critic extrapolates, and that is where its
estimate goes wrong. The distance between a policy's actions and the
behaviour's actions on the fingerprint states (states drawn from the data, so
the behaviour's action there is recorded) measures it. The selector takes it
as ``ActivePolicySelector(..., ope_trust="support", ope_support=...)``, which
lets the OPE noise grow with it, the growth fitted from the returns.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_aops.offline.fingerprint import PolicyFingerprint
    >>> obs = torch.randn(40, 3)
    >>> data = TensorDict(observation=obs, action=obs[:, :1].clone(), batch_size=[40])
    >>> on = TensorDictModule(lambda o: o[:, :1], ["observation"], ["action"])
    >>> off = TensorDictModule(lambda o: -o[:, :1], ["observation"], ["action"])
    >>> fp = PolicyFingerprint(num_states=10, seed=0).fit(data)
    >>> d = support_distances(fp([on, off]), behaviour_actions(fp, data))
    >>> bool(d[0] == 0) and bool(d[1] > 0)
    True

FQE's own signal of extrapolation is :func:`value_excess`: how far each
estimate lies above the best discounted return of any episode in the data (a
Q-value the data never showed). On the noisy offline zoo it tells where FQE
errs better than the action distance (docs/offline_zoo.md), and is passed the
same way (``ope_support=value_excess(result.value, data, gamma=0.99)``).
"""

from __future__ import annotations

import torch

from ..errors import DataError, NotFoundError
from ._fqe_data import FEW_TRANSITIONS, MIN_TRANSITIONS, check_transitions, count_transitions
from .fingerprint import PolicyFingerprint, _stored_data

__all__ = [
    "FEW_TRANSITIONS",
    "MIN_TRANSITIONS",
    "behaviour_actions",
    "check_transitions",
    "count_transitions",
    "episode_returns",
    "support_distances",
    "value_excess",
]


def behaviour_actions(
    fingerprint: PolicyFingerprint, data, *, action_key: str | tuple[str, ...] | None = None
) -> torch.Tensor:
    """The dataset's own actions on the fingerprint's states, `(S, *action_shape)`.

    Args:
        fingerprint: a fitted :class:`PolicyFingerprint` (its ``indices`` are
            positions in ``data``).
        data: the replay buffer or TensorDict the fingerprint was fitted on.
        action_key: key of the actions (default: the fingerprint's ``action_key``).

    Raises:
        ValueError: the fingerprint is not fitted, or ``data`` is shorter than its indices.
        KeyError: no actions under ``action_key``.
    """
    if fingerprint.indices is None:
        raise DataError(
            "Expected a fitted PolicyFingerprint, got one without states; call fit(data) first."
        )
    td = _stored_data(data)
    key = fingerprint.action_key if action_key is None else action_key
    if key not in td.keys(True, True):
        raise NotFoundError(
            f"Expected actions under {key!r} in the data, got keys "
            f"{sorted(map(str, td.keys(True, True)))}; pass action_key=."
        )
    idx = fingerprint.indices
    if int(idx.max()) >= td.shape[0]:
        raise DataError(
            f"Expected the data the fingerprint was fitted on ({int(idx.max()) + 1}+ "
            f"transitions), got {td.shape[0]}."
        )
    return td[idx].get(key).clone()


def support_distances(
    actions: torch.Tensor, behaviour: torch.Tensor, *, scale: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean distance between each policy's actions and the data's actions, `(K,)`.

    Continuous actions: the mean over states of the Euclidean distance
    (each dimension divided by ``scale`` first, e.g. the fingerprint's
    ``action_scale``); integer actions: the fraction of states where they differ.

    Args:
        actions: `(K, S, *action_shape)` actions of K policies on the fingerprint
            states (``fingerprint(policies)``).
        behaviour: `(S, *action_shape)` the data's actions there
            (:func:`behaviour_actions`).
        scale: optional `(action_dim,)` per-dimension scale.

    Returns:
        `(K,)` float64 distances, 0 for a policy that takes the data's actions.
    """
    if actions.ndim < 2 or tuple(actions.shape[1:]) != tuple(behaviour.shape):
        raise DataError(
            "Expected `actions` of shape (K, *behaviour.shape) = (K, "
            f"{', '.join(map(str, behaviour.shape))}), got {tuple(actions.shape)}."
        )
    k, s = actions.shape[:2]
    if not actions.is_floating_point():
        return (actions != behaviour).reshape(k, s, -1).any(-1).double().mean(1)
    diff = (actions.double() - behaviour.double()).reshape(k, s, -1)
    if scale is not None:
        diff = diff / scale.double().reshape(1, 1, -1)
    return diff.norm(dim=-1).mean(1)


def episode_returns(
    data,
    *,
    gamma: float,
    reward_key: str | tuple[str, ...] = ("next", "reward"),
    init_key: str = "is_init",
) -> torch.Tensor:
    """Discounted return of every episode of the dataset from its first step, `(E,)`.

    Episodes are the runs of stored transitions that start where ``init_key``
    (TorchRL's ``InitTracker`` flag) is True; the first transition always starts one.

    Args:
        data: a replay buffer or TensorDict of transitions, in storage order.
        gamma: discount factor in `(0, 1]`.
        reward_key: key of the rewards.
        init_key: key of the episode-start flags.

    Raises:
        ValueError: `gamma` outside `(0, 1]`, or no transitions.
        KeyError: no rewards or start flags under the keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("next", "reward"): torch.tensor([[1.0], [1.0], [2.0]]),
        ...                  "is_init": torch.tensor([[True], [False], [True]])}, batch_size=[3])
        >>> episode_returns(td, gamma=0.5)
        tensor([1.5000, 2.0000], dtype=torch.float64)
    """
    if not 0.0 < gamma <= 1.0:
        raise DataError(f"Expected `gamma` in (0, 1], got {gamma!r}.")
    td = _stored_data(data)
    keys = td.keys(True, True)
    for key, arg in ((reward_key, "reward_key"), (init_key, "init_key")):
        if key not in keys:
            raise NotFoundError(
                f"Expected {key!r} in the data, got keys {sorted(map(str, keys))}; pass {arg}=."
            )
    reward = td.get(reward_key).double().reshape(td.shape[0], -1).sum(-1)
    if reward.numel() == 0:
        raise DataError("Expected at least one transition in `data`, got none.")
    start = td.get(init_key).reshape(td.shape[0], -1).any(-1).clone()
    start[0] = True
    episode = start.long().cumsum(0) - 1
    first = torch.nonzero(start).squeeze(-1)
    t = torch.arange(reward.numel()) - first[episode]
    disc = reward * torch.as_tensor(gamma, dtype=torch.float64) ** t
    return torch.zeros(len(first), dtype=torch.float64).index_add_(0, episode, disc)


def value_excess(values, data, *, gamma: float, **keys) -> torch.Tensor:
    """How far each OPE estimate lies above the data's best episode return, `(K,)`, 0 inside.

    Args:
        values: `(K,)` estimated values (e.g. ``FQE(...).fit(data).value``).
        data: the dataset the estimates were fitted on.
        gamma: the estimates' discount factor.
        **keys: ``reward_key`` / ``init_key`` of :func:`episode_returns`.

    Returns:
        `(K,)` float64 `max(value - max episode return, 0)`.

    Raises:
        ValueError: `values` not finite (e.g. a diverged FQE critic: drop or replace it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("next", "reward"): torch.ones(4, 1),
        ...                  "is_init": torch.tensor([[True], [False], [True], [False]])},
        ...                 batch_size=[4])
        >>> value_excess(torch.tensor([1.0, 2.5]), td, gamma=1.0)  # best episode: 2
        tensor([0.0000, 0.5000], dtype=torch.float64)
    """
    v = torch.as_tensor(values, dtype=torch.float64).reshape(-1)
    if not torch.isfinite(v).all():
        bad = torch.nonzero(~torch.isfinite(v)).reshape(-1).tolist()
        raise DataError(
            f"Expected `values` to be finite, got {v[bad[0]].item()} for policy {bad[0]}; "
            "drop the policy or replace its estimate."
        )
    best = episode_returns(data, gamma=gamma, **keys).max()
    return (v - best).clamp_min(0.0)
