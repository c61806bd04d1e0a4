"""Policy and env factories shared by the examples and the `torchrl-aops` CLI.

The CLI rebuilds each checkpoint's policy from a `module:function` factory, so
the architecture lives here, importable with `examples/` on `PYTHONPATH`:

    PYTHONPATH=examples torchrl-aops select CKPT_DIR --policy-factory policies:make_policy ...

A script under `examples/` imports it directly (Python puts the script's folder
on `sys.path`).
"""

from __future__ import annotations

from torch import nn

OBS_DIM = 4
"""CartPole-v1 observation size."""
NUM_ACTIONS = 2
"""CartPole-v1 actions (push left, push right)."""
HIDDEN = 64
"""Width of the Q-network's hidden layers."""


def make_policy() -> nn.Module:
    """A fresh greedy Q-value actor for gymnasium CartPole-v1 (one-hot actions).

    Every checkpoint of `select_after_training.py` holds this module's weights
    under the `policy` component.
    """
    from torchrl.data import OneHot
    from torchrl.modules import MLP, QValueActor

    net = MLP(in_features=OBS_DIM, out_features=NUM_ACTIONS, num_cells=[HIDDEN, HIDDEN])
    return QValueActor(net, in_keys=["observation"], spec=OneHot(NUM_ACTIONS))


def make_env():
    """CartPole-v1 with episode starts marked (`is_init`), which FQE reads in the offline data."""
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    return TransformedEnv(GymEnv("CartPole-v1"), InitTracker())
