"""Offline training runs of the offline zoo: TD3+BC, IQL and behaviour cloning on one dataset.

Private helpers of :mod:`torchrl_aops.integrations.zoo.offline`. Every run
trains only on the fixed transitions of the dataset (no environment step) with
TorchRL's own loss modules (:class:`torchrl.objectives.TD3BCLoss`,
:class:`torchrl.objectives.IQLLoss`; behaviour cloning is the mean squared
error to the data's actions) and returns the actor's weights at the requested
gradient steps. Every actor is the zoo's deterministic tanh MLP
(``{"type": "td3_actor"}``): IQL trains a ``TanhNormal`` actor whose location
net has the same layout, and its candidate is that net with the tanh (the
distribution's deterministic action).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

StateDict = dict[str, torch.Tensor]
# Actions of the data sit on the bounds (noise clamped to [-1, 1]); a TanhNormal log-density
# there is -inf, so IQL's advantage-weighted likelihood sees them just inside.
_IQL_ACTION_BOUND = 0.999


def _snapshot(module: nn.Module) -> StateDict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _batches(data: TensorDictBase, batch_size: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    n = data.shape[0]
    while True:
        yield data[torch.randint(n, (batch_size,), generator=gen)]


def _qnet(obs_dim: int, action_dim: int, hidden: Sequence[int]) -> TensorDictModuleBase:
    from torchrl.modules import MLP, ValueOperator

    mlp = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden))
    return ValueOperator(mlp, in_keys=["observation", "action"])


def train_bc(
    data: TensorDictBase,
    make_actor: Callable[[], TensorDictModuleBase],
    *,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """Behaviour cloning: the actor's squared error to the data's actions; `(step, state)` pairs."""
    torch.manual_seed(seed)
    actor = make_actor()
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    out, batches = [], _batches(data, batch_size, seed)
    for step in range(1, max(steps) + 1):
        batch = next(batches)
        pred = actor(batch.select("observation").clone()).get("action")
        loss = (pred - batch.get("action")).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step in steps:
            out.append((step, _snapshot(actor)))
    return out


def train_td3bc(
    data: TensorDictBase,
    make_actor: Callable[[], TensorDictModuleBase],
    *,
    obs_dim: int,
    action_dim: int,
    hidden: Sequence[int],
    alpha: float,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    gamma: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """TD3+BC (:class:`torchrl.objectives.TD3BCLoss` with weight `alpha` on the Q term)."""
    from torchrl.data import Bounded
    from torchrl.objectives import SoftUpdate, TD3BCLoss, ValueEstimators

    torch.manual_seed(seed)
    actor, qnet = make_actor(), _qnet(obs_dim, action_dim, hidden)
    spec = Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))
    with torch.no_grad():
        qnet(actor(data[:2].select("observation").clone()))
    loss = TD3BCLoss(actor, qnet, action_spec=spec, alpha=float(alpha))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    updater = SoftUpdate(loss, tau=0.005)
    opt_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=lr)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=lr)
    out, batches = [], _batches(data, batch_size, seed)
    for step in range(1, max(steps) + 1):
        batch = next(batches)
        q_loss, _ = loss.qvalue_loss(batch)
        opt_q.zero_grad()
        q_loss.backward()
        opt_q.step()
        if step % 2 == 0:  # TD3's delayed actor update
            a_loss, _ = loss.actor_loss(batch)
            opt_actor.zero_grad()
            a_loss.backward()
            opt_actor.step()
            updater.step()
        if step in steps:
            out.append((step, _snapshot(actor)))
    return out


def train_iql(
    data: TensorDictBase,
    *,
    obs_dim: int,
    action_dim: int,
    hidden: Sequence[int],
    expectile: float,
    temperature: float,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    gamma: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """IQL (:class:`torchrl.objectives.IQLLoss`); returns the location net as a tanh actor."""
    from tensordict.nn import TensorDictSequential
    from tensordict.nn.distributions import AddStateIndependentNormalScale
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import IQLLoss, SoftUpdate, ValueEstimators

    torch.manual_seed(seed)
    mlp = MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden))
    # Same parameter names as the zoo's td3_actor (``module.0.*``): its state loads there.
    loc = TensorDictModule(nn.Sequential(mlp), in_keys=["observation"], out_keys=["loc"])
    scale = TensorDictModule(
        AddStateIndependentNormalScale(action_dim, init_value=-1.0),
        in_keys=["loc"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        TensorDictSequential(loc, scale),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=False,
    )
    qnet = _qnet(obs_dim, action_dim, hidden)
    value = ValueOperator(
        MLP(in_features=obs_dim, out_features=1, num_cells=list(hidden)),
        in_keys=["observation"],
    )
    loss = IQLLoss(actor, qnet, value, expectile=expectile, temperature=temperature)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    out, batches = [], _batches(data, batch_size, seed)
    for step in range(1, max(steps) + 1):
        batch = next(batches)
        batch.set("action", batch.get("action").clamp(-_IQL_ACTION_BOUND, _IQL_ACTION_BOUND))
        losses = loss(batch)
        total = losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_value"]
        opt.zero_grad()
        total.backward()
        opt.step()
        updater.step()
        if step in steps:
            out.append((step, _snapshot(loc)))
    return out
