"""The zoos' policy and Q networks, rebuilt from a policy's config in ``zoo.json``.

Private helpers of :mod:`torchrl_aops.integrations.zoo.snapshots` (which exports
:func:`make_policy`): every zoo, snapshot, offline or suite, stores its policies as state
dicts beside the config that rebuilds the module they load into.
"""

from __future__ import annotations

from typing import Any

from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_aops.errors import ArgumentError


def make_policy(config: dict[str, Any]) -> TensorDictModuleBase:
    """Rebuild a zoo policy module (untrained weights) from its config in ``zoo.json``.

    Args:
        config: ``{"type": "td3_actor", "obs_dim", "action_dim", "hidden"}``
            (a deterministic tanh MLP writing ``"action"`` in `[-1, 1]`) or
            ``{"type": "dqn_qvalue", "obs_dim", "n_actions", "hidden"}`` (a
            :class:`torchrl.modules.QValueActor` writing the greedy integer
            ``"action"`` and ``"action_value"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> p = make_policy({"type": "td3_actor", "obs_dim": 5, "action_dim": 1, "hidden": [8]})
        >>> p(TensorDict(observation=torch.zeros(3, 5), batch_size=[3]))["action"].shape
        torch.Size([3, 1])
    """
    from tensordict.nn import TensorDictModule
    from torchrl.data import Categorical
    from torchrl.modules import MLP, QValueActor

    kind = config.get("type")
    hidden = list(config.get("hidden", (64, 64)))
    if kind == "td3_actor":
        mlp = MLP(
            in_features=config["obs_dim"], out_features=config["action_dim"], num_cells=hidden
        )
        return TensorDictModule(
            nn.Sequential(mlp, nn.Tanh()), in_keys=["observation"], out_keys=["action"]
        )
    if kind == "dqn_qvalue":
        mlp = MLP(in_features=config["obs_dim"], out_features=config["n_actions"], num_cells=hidden)
        return QValueActor(mlp, in_keys=["observation"], spec=Categorical(config["n_actions"]))
    raise ArgumentError(
        f"Expected `config['type']` in ('td3_actor', 'dqn_qvalue'), got {kind!r}; "
        "pass a policy config read from a zoo's zoo.json."
    )


def _qnet_for_td3(obs_dim: int, action_dim: int, hidden) -> TensorDictModuleBase:
    from torchrl.modules import MLP, ValueOperator

    mlp = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden))
    return ValueOperator(mlp, in_keys=["observation", "action"])
