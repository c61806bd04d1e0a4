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
"""

from __future__ import annotations

import torch

from .fingerprint import PolicyFingerprint, _stored_data

__all__ = ["behaviour_actions", "support_distances"]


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
        raise ValueError(
            "Expected a fitted PolicyFingerprint, got one without states; call fit(data) first."
        )
    td = _stored_data(data)
    key = fingerprint.action_key if action_key is None else action_key
    if key not in td.keys(True, True):
        raise KeyError(
            f"Expected actions under {key!r} in the data, got keys "
            f"{sorted(map(str, td.keys(True, True)))}; pass action_key=."
        )
    idx = fingerprint.indices
    if int(idx.max()) >= td.shape[0]:
        raise ValueError(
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
        raise ValueError(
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
