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


def _descend(
    data: TensorDictBase,
    loss_of: Callable[[TensorDictBase], torch.Tensor],
    opt: torch.optim.Optimizer,
    keep: nn.Module,
    *,
    steps: Sequence[int],
    batch_size: int,
    seed: int,
    updater=None,
) -> list[tuple[int, StateDict]]:
    """Gradient steps on `loss_of(batch)` (one optimiser, then the target `updater`, if any)
    over seeded batches of `data`; `keep`'s weights at each of `steps`."""
    out, batches = [], _batches(data, batch_size, seed)
    for step in range(1, max(steps) + 1):
        loss = loss_of(next(batches))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if updater is not None:
            updater.step()
        if step in steps:
            out.append((step, _snapshot(keep)))
    return out


def _clamped(batch: TensorDictBase) -> TensorDictBase:
    """`batch` with its actions just inside the bounds (a TanhNormal's support)."""
    batch.set("action", batch.get("action").clamp(-_IQL_ACTION_BOUND, _IQL_ACTION_BOUND))
    return batch


def _qnet(obs_dim: int, action_dim: int, hidden: Sequence[int]) -> TensorDictModuleBase:
    from torchrl.modules import MLP, ValueOperator

    mlp = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden))
    return ValueOperator(mlp, in_keys=["observation", "action"])


def _tanh_normal_actor(obs_dim: int, action_dim: int, hidden: Sequence[int]):
    """A TanhNormal actor whose location net has the zoo's td3_actor layout (``module.0.*``):
    `(location module, actor)`; the location net's state loads into ``make_policy``'s actor,
    whose tanh is the distribution's deterministic action."""
    from tensordict.nn import TensorDictSequential
    from tensordict.nn.distributions import AddStateIndependentNormalScale
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    mlp = MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden))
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
    return loc, actor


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

    def loss_of(batch: TensorDictBase) -> torch.Tensor:
        pred = actor(batch.select("observation").clone()).get("action")
        return (pred - batch.get("action")).square().mean()

    return _descend(data, loss_of, opt, actor, steps=steps, batch_size=batch_size, seed=seed)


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
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import IQLLoss, SoftUpdate, ValueEstimators

    torch.manual_seed(seed)
    loc, actor = _tanh_normal_actor(obs_dim, action_dim, hidden)
    qnet = _qnet(obs_dim, action_dim, hidden)
    value = ValueOperator(
        MLP(in_features=obs_dim, out_features=1, num_cells=list(hidden)),
        in_keys=["observation"],
    )
    loss = IQLLoss(actor, qnet, value, expectile=expectile, temperature=temperature)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)

    def loss_of(batch: TensorDictBase) -> torch.Tensor:
        losses = loss(_clamped(batch))
        return losses["loss_actor"] + losses["loss_qvalue"] + losses["loss_value"]

    return _descend(
        data, loss_of, opt, loc, steps=steps, batch_size=batch_size, seed=seed, updater=updater
    )


def train_cql(
    data: TensorDictBase,
    *,
    obs_dim: int,
    action_dim: int,
    hidden: Sequence[int],
    min_q_weight: float,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    gamma: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """CQL (:class:`torchrl.objectives.CQLLoss`, the conservative weight `min_q_weight`);
    returns the location net as a tanh actor, as :func:`train_iql`."""
    from torchrl.data import Bounded
    from torchrl.objectives import CQLLoss, SoftUpdate, ValueEstimators

    torch.manual_seed(seed)
    loc, actor = _tanh_normal_actor(obs_dim, action_dim, hidden)
    qnet = _qnet(obs_dim, action_dim, hidden)
    spec = Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,))
    loss = CQLLoss(actor, qnet, action_spec=spec, min_q_weight=float(min_q_weight), num_random=4)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)

    def loss_of(batch: TensorDictBase) -> torch.Tensor:
        losses = loss(_clamped(batch))
        total = sum(v for k, v in losses.items() if k.startswith("loss_") and v.requires_grad)
        assert isinstance(total, torch.Tensor), "CQLLoss's actor and Q-value losses have grads"
        return total

    return _descend(
        data, loss_of, opt, loc, steps=steps, batch_size=batch_size, seed=seed, updater=updater
    )


def train_bc_discrete(
    data: TensorDictBase,
    make_qnet: Callable[[], TensorDictModuleBase],
    *,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """Behaviour cloning of integer actions: cross-entropy of the Q-net's outputs as logits
    (its greedy action is the most likely one)."""
    torch.manual_seed(seed)
    qnet = make_qnet()
    opt = torch.optim.Adam(qnet.parameters(), lr=lr)

    def loss_of(batch: TensorDictBase) -> torch.Tensor:
        logits = qnet(batch.select("observation").clone()).get("action_value")
        return nn.functional.cross_entropy(logits, batch.get("action").reshape(-1))

    return _descend(data, loss_of, opt, qnet, steps=steps, batch_size=batch_size, seed=seed)


def train_dqn_offline(
    data: TensorDictBase,
    make_qnet: Callable[[], TensorDictModuleBase],
    *,
    cql_weight: float,
    steps: Sequence[int],
    batch_size: int,
    lr: float,
    gamma: float,
    seed: int,
) -> list[tuple[int, StateDict]]:
    """Double DQN on the fixed data (:class:`torchrl.objectives.DQNLoss` with its target
    network), plus, with `cql_weight > 0`, the discrete CQL term
    ``cql_weight * mean(logsumexp_a Q(s, a) - Q(s, a_data))``.

    Not :class:`torchrl.objectives.DiscreteCQLLoss`: in TorchRL 0.15 its TD target is
    computed with the online network (it passes ``params=`` where the estimator reads
    ``target_params=``), so its target network changes nothing; DQNLoss's target is right.
    """
    from torchrl.objectives import DQNLoss, SoftUpdate

    torch.manual_seed(seed)
    qnet = make_qnet()
    loss = DQNLoss(qnet, action_space=qnet.spec, delay_value=True, double_dqn=True)
    loss.make_value_estimator(gamma=gamma)
    updater = SoftUpdate(loss, tau=0.005)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)

    def loss_of(batch: TensorDictBase) -> torch.Tensor:
        total = loss(batch.clone())["loss"]
        if cql_weight > 0:
            q = qnet(batch.select("observation").clone()).get("action_value")
            q_data = q.gather(-1, batch.get("action").reshape(-1, 1)).squeeze(-1)
            total = total + cql_weight * (torch.logsumexp(q, -1) - q_data).mean()
        return total

    return _descend(
        data, loss_of, opt, qnet, steps=steps, batch_size=batch_size, seed=seed, updater=updater
    )
