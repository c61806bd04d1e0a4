"""Discrete actions as they come: integer or one-hot, conformed to what the env expects.

:func:`conform_actions` (exported by :mod:`torchrl_aops.workflow.datasets`) reads how the
env's action spec (or, without one, the policies) write a discrete action and converts
the data's actions to it, naming what it cannot convert.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..errors import DataError


@dataclass(frozen=True)
class _Encoding:
    """How the env (or the policies) write a discrete action: integer or one-hot."""

    one_hot: bool
    shape: tuple[int, ...]  # per transition: () or (1,) for an integer, (n,) for one-hot
    dtype: torch.dtype
    n: int | None  # number of actions, when known


def _encoding_of_spec(spec: Any, key: Any) -> _Encoding | None:
    from torchrl.data import Categorical, Composite, OneHot

    if isinstance(spec, Composite):
        try:
            spec = spec[key]
        except KeyError:
            return None
    if isinstance(spec, OneHot):
        return _Encoding(True, tuple(spec.shape), spec.dtype, int(spec.space.n))
    if isinstance(spec, Categorical):
        return _Encoding(False, tuple(spec.shape), spec.dtype, int(spec.space.n))
    return None


def _encoding_of_policy(policy: Any, td: Any, key: Any) -> _Encoding | None:
    """What the policy writes on two of the states (its `spec` when it cannot run on them).

    The output decides: a QValueActor's `OneHot` spec says `bool` and it writes `int64`.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    spec = _encoding_of_spec(getattr(policy, "spec", None), key)
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            act = policy(td[:2].clone()).get(key)
    except Exception:  # noqa: BLE001 - the policy is checked (and its error reported) later
        return spec
    if not isinstance(act, torch.Tensor) or act.is_floating_point():
        return None
    shape, n = tuple(act.shape[1:]), spec.n if spec is not None else None
    if shape in ((), (1,)):
        return _Encoding(False, shape, act.dtype, n)
    if len(shape) == 1:
        return _Encoding(True, shape, act.dtype, shape[0])
    return None


def _integral(action: torch.Tensor) -> bool:
    if action.dtype == torch.bool or not action.is_floating_point():
        return True
    return bool(torch.isfinite(action).all() and (action == action.round()).all())


def _is_one_hot(action: torch.Tensor) -> bool:
    if action.dim() != 2 or action.shape[-1] < 2 or not _integral(action):
        return False
    return bool(((action == 0) | (action == 1)).all() and (action.sum(-1) == 1).all())


def _convert(action: torch.Tensor, want: _Encoding, what: str) -> torch.Tensor:
    n_rows = action.shape[0]
    if tuple(action.shape[1:]) == want.shape and (
        _is_one_hot(action) if want.one_hot else _integral(action)
    ):
        return action.to(want.dtype)
    if _is_one_hot(action):
        index = action.long().argmax(-1)
    elif _integral(action) and action[0].numel() == 1:
        index = action.reshape(n_rows).round().long()
    else:
        raise DataError(
            f"Expected the dataset's {what} to be discrete actions (integers of shape (N,) or "
            f"(N, 1), or one-hot (N, n)) as the env and policies use "
            f"{'one-hot ' if want.one_hot else 'integer '}actions of shape {want.shape}, got "
            f"shape {tuple(action.shape)} ({action.dtype}); check --dataset and --env."
        )
    n = want.n
    if len(index) and (int(index.min()) < 0 or (n is not None and int(index.max()) >= n)):
        raise DataError(
            f"Expected the dataset's {what} in [0, {n}) (the env's {n} actions), got values in "
            f"[{int(index.min())}, {int(index.max())}]; check that --dataset was recorded in "
            "--env."
        )
    if want.one_hot:
        return torch.nn.functional.one_hot(index, want.shape[-1]).to(want.dtype)
    return index.to(want.dtype).reshape(n_rows, *want.shape)


def conform_actions(
    data: Any,
    *,
    action_spec: Any = None,
    policies: Any = (),
    action_key: Any = "action",
) -> Any:
    """The data with its discrete actions in the encoding the env and the policies use.

    Gymnasium and Minari give integer actions (`(N,)` or `(N, 1)`), TorchRL's
    `GymEnv` one-hot ones (`(N, n)`) unless `categorical_action_encoding=True`:
    whichever the data holds is converted, once, to what the env's action spec
    (or else the first policy's `spec`, or else its output on two states) says.
    Continuous actions, and discrete ones already in the right encoding, are
    left alone (the data is returned as is).

    Args:
        data: a TensorDict or replay buffer of transitions.

    Keyword Args:
        action_spec: the env's action spec (`env.action_spec`); the policies' when `None`.
        policies: the candidate policies (their `spec`, or the action they write).
        action_key: where the action is.

    Returns:
        `data` itself, or a TensorDict of its transitions with `action_key` (and
        `("next", action_key)` when present) converted.

    Raises:
        ValueError: actions that are not discrete, or out of the env's range
            (the message names `--dataset` and `--env`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> td = TensorDict({"action": torch.tensor([0, 2, 1])}, [3])
        >>> conform_actions(td, action_spec=OneHot(3, dtype=torch.int64))["action"].tolist()
        [[1, 0, 0], [0, 0, 1], [0, 1, 0]]
    """
    from tensordict import TensorDictBase

    td = data if isinstance(data, TensorDictBase) else data[:]
    if action_key not in td.keys(include_nested=True):
        return data
    want = _encoding_of_spec(action_spec, action_key) if action_spec is not None else None
    for policy in () if action_spec is not None else policies:
        want = _encoding_of_policy(policy, td, action_key)
        break
    if want is None:
        return data
    converted = {}
    for key in (action_key, ("next", action_key)):
        if key in td.keys(include_nested=True):
            action = td.get(key)
            new = _convert(action, want, "actions" if key == action_key else repr(key))
            if new is not action:
                converted[key] = new
    if not converted:
        return data
    out = td.copy()
    for key, value in converted.items():
        out.set(key, value)
    return out
