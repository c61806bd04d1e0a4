"""Training loops, behaviour data and ground-truth rollouts for the policy zoos.

Private helpers of :mod:`torchrl_aops.integrations.zoo.snapshots`: a short TD3 run
(dm-control cartpole swingup) and a short DQN run (gymnasium CartPole-v1),
both with TorchRL losses and collectors, a behaviour dataset collected with
TorchRL rollouts, and the true discounted value of every candidate measured
with the raw simulators stepped in lockstep (one batched policy call per step).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type

StateDict = dict[str, torch.Tensor]


@dataclass(frozen=True)
class TrainConfig:
    """Budget of one zoo build (see ``zoo._BUILD_CONFIGS``)."""

    seeds: int  # independent training runs
    total_frames: int  # env steps per run
    init_random_frames: int
    frames_per_batch: int
    updates_per_batch: int
    snapshot_every: int  # frames between saved snapshots (a candidate each)
    batch_size: int
    lr: float
    hidden: tuple[int, ...]
    max_steps: int  # episode length cap (the task's own limit in full builds)
    dataset_episodes: int
    eval_episodes: int
    # behaviour mixture of the offline dataset (see ``zoo._behaviours``): every
    # snapshot perturbed at each of these noise levels (Gaussian action noise
    # sigma for swingup, epsilon-greedy epsilon for CartPole), snapshot j of a
    # run drawn with weight ``1 + stage_bias * j / (J - 1)`` (later, better
    # snapshots more often, so that the states good policies visit are covered),
    # and uniformly random actions drawn with probability ``random_fraction``.
    behaviour_noise: tuple[float, ...] = (0.3, 0.6)
    stage_bias: float = 0.0
    random_fraction: float = 0.0


@dataclass(frozen=True)
class Perturbation:
    """A stochastic cartpole swingup: wider initial states and actuator noise.

    Every draw comes from a generator seeded by the episode's task seed, so two
    policies run on the same seed meet the same initial state and the same
    noise sequence (paired episodes stay paired).

    Attributes:
        init_angle: half-width (radians) of a uniform offset added to the
            pole's initial angle (dm-control: pi plus 0.01 randn, hanging down).
        init_velocity: standard deviation of a Gaussian added to the initial
            cart and pole velocities.
        action_noise: standard deviation of the Gaussian noise the actuator
            adds to every action (the sum clamped to `[-1, 1]`); the dataset
            records the commanded action.
    """

    init_angle: float = 0.0
    init_velocity: float = 0.0
    action_noise: float = 0.0


def _perturbed_reset(env, perturb: Perturbation | None, rng: np.random.Generator | None):
    ts = env.reset()
    if perturb is None or rng is None or not (perturb.init_angle or perturb.init_velocity):
        return ts
    physics = env.physics
    with physics.reset_context():
        physics.named.data.qpos["hinge_1"] += rng.uniform(-perturb.init_angle, perturb.init_angle)
        physics.named.data.qvel[:] += perturb.init_velocity * rng.standard_normal(physics.model.nv)
    return ts._replace(observation=env.task.get_observation(physics))


def _perturbed_step(env, action: np.ndarray, perturb: Perturbation | None, rng):
    if perturb is not None and rng is not None and perturb.action_noise:
        action = action + perturb.action_noise * rng.standard_normal(action.shape)
        action = np.clip(action, -1.0, 1.0)
    return env.step(action)


def _episode_rng(perturb: Perturbation | None, task_seed: int) -> np.random.Generator | None:
    return None if perturb is None else np.random.default_rng([task_seed, 0x5EED])


def _snapshot(module: torch.nn.Module) -> StateDict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _collector(env_fn, policy, cfg: TrainConfig):
    from torchrl.collectors import Collector

    return Collector(
        env_fn,
        policy,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.total_frames,
        init_random_frames=cfg.init_random_frames,
        auto_register_policy_transforms=False,
    )


def _buffer(capacity: int, batch_size: int):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    return ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size)


def train_td3(
    env_fn: Callable[[], EnvBase],
    make_actor: Callable[[], TensorDictModuleBase],
    make_qnet: Callable[[], TensorDictModuleBase],
    cfg: TrainConfig,
    *,
    seed: int,
    on_frames: Callable[[int], None] | None = None,
) -> list[tuple[int, StateDict]]:
    """Short TD3 run (`torchrl.objectives.TD3Loss`); returns `(frames, actor state)` pairs.

    `on_frames(n)` is called with the frames of each collected batch (a progress bar).
    """
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule
    from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

    torch.manual_seed(seed)
    env = env_fn()
    env.set_seed(seed)
    actor, qnet = make_actor(), make_qnet()
    with torch.no_grad():
        qnet(actor(env.fake_tensordict()))
    explore = TensorDictSequential(
        actor,
        AdditiveGaussianModule(
            env.action_spec, sigma_init=0.2, sigma_end=0.2, annealing_num_steps=1
        ),
    )
    loss = TD3Loss(
        actor,
        qnet,
        action_spec=env.action_spec,
        delay_actor=True,
        delay_qvalue=True,
        policy_noise=0.2,
        noise_clip=0.5,
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    opt_actor = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=cfg.lr)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=cfg.lr)
    rb = _buffer(cfg.total_frames, cfg.batch_size)
    snapshots = [(0, _snapshot(actor))]
    frames, n_updates = 0, 0
    collector = _collector(lambda: env, explore, cfg)
    for batch in collector:
        frames += batch.numel()
        if on_frames is not None:
            on_frames(batch.numel())
        rb.extend(batch.reshape(-1).exclude("collector"))
        if frames >= cfg.init_random_frames:
            for _ in range(cfg.updates_per_batch):
                sample = rb.sample()
                q_loss, _ = loss.value_loss(sample)
                opt_q.zero_grad()
                q_loss.backward()
                opt_q.step()
                n_updates += 1
                if n_updates % 2 == 0:  # TD3's delayed policy update
                    a_loss, _ = loss.actor_loss(sample)
                    opt_actor.zero_grad()
                    a_loss.backward()
                    opt_actor.step()
                    updater.step()
        if frames % cfg.snapshot_every == 0:
            snapshots.append((frames, _snapshot(actor)))
    collector.shutdown()
    return snapshots


def train_dqn(
    env_fn: Callable[[], EnvBase],
    make_qnet: Callable[[], TensorDictModuleBase],
    cfg: TrainConfig,
    *,
    seed: int,
    on_frames: Callable[[int], None] | None = None,
) -> list[tuple[int, StateDict]]:
    """Short DQN run (`torchrl.objectives.DQNLoss`); returns `(frames, Q-net state)` pairs.

    `on_frames(n)` is called with the frames of each collected batch (a progress bar).
    """
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import EGreedyModule
    from torchrl.objectives import DQNLoss, SoftUpdate

    torch.manual_seed(seed)
    env = env_fn()
    env.set_seed(seed)
    qnet = make_qnet()
    greedy = EGreedyModule(
        env.action_spec,
        eps_init=1.0,
        eps_end=0.05,
        annealing_num_steps=max(1, cfg.total_frames // 2),
    )
    explore = TensorDictSequential(qnet, greedy)
    loss = DQNLoss(qnet, action_space=env.action_spec, delay_value=True, double_dqn=True)
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, eps=0.99)
    opt = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    rb = _buffer(cfg.total_frames, cfg.batch_size)
    snapshots = [(0, _snapshot(qnet))]
    frames = 0
    collector = _collector(lambda: env, explore, cfg)
    for batch in collector:
        frames += batch.numel()
        if on_frames is not None:
            on_frames(batch.numel())
        greedy.step(batch.numel())
        rb.extend(batch.reshape(-1).exclude("collector"))
        if frames >= cfg.init_random_frames:
            for _ in range(cfg.updates_per_batch):
                out = loss(rb.sample())
                opt.zero_grad()
                out["loss"].backward()
                opt.step()
                updater.step()
        if frames % cfg.snapshot_every == 0:
            snapshots.append((frames, _snapshot(qnet)))
    collector.shutdown()
    return snapshots


_DATASET_KEYS = (
    "observation",
    "action",
    "step_count",
    "is_init",
    "done",
    "terminated",
    "truncated",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "step_count"),
    ("next", "is_init"),
)


def _draw(probs: torch.Tensor, gen: torch.Generator) -> int:
    """One behaviour index (uniform draws keep the stream of the unweighted collector)."""
    if bool((probs == probs[0]).all()):
        return int(torch.randint(len(probs), (1,), generator=gen))
    return int(torch.multinomial(probs, 1, generator=gen))


def collect_dataset(
    env: EnvBase,
    behaviours: Sequence[Callable[[TensorDictBase], TensorDictBase]],
    *,
    episodes: int,
    max_steps: int,
    seed: int,
    weights: Sequence[float] | None = None,
):
    """Roll out `episodes` episodes, each with a randomly drawn behaviour, into a replay buffer.

    `weights` (default uniform) are the relative probabilities of the behaviours.
    """
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    gen = torch.Generator().manual_seed(seed)
    probs = torch.as_tensor(
        [1.0] * len(behaviours) if weights is None else list(weights), dtype=torch.float64
    )
    env.set_seed(seed)
    chunks = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            b = behaviours[_draw(probs, gen)]
            td = env.rollout(max_steps, b, break_when_any_done=True)
            keys = [k for k in _DATASET_KEYS if k in td.keys(True)]
            chunks.append(td.select(*keys))
    data = torch.cat(chunks, 0)
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    rb.extend(data)
    return rb


def collect_dataset_dmc(
    behaviours: Sequence[Callable[[TensorDictBase], TensorDictBase]],
    *,
    episodes: int,
    max_steps: int,
    seed: int,
    weights: Sequence[float] | None = None,
    perturb: Perturbation | None = None,
):
    """:func:`collect_dataset` for cartpole swingup on the raw dm-control simulator.

    The same transitions (keys, dtypes, shapes) as a TorchRL rollout of
    ``make_zoo_env("cartpole_swingup")`` (``CatTensors`` + ``DoubleToFloat`` +
    ``StepCounter`` + ``InitTracker``), several times faster because it skips
    TorchRL's per-step env machinery; episode ``e`` runs on the task seeded
    ``seed + e``. With `perturb`, the task is the stochastic one of
    :class:`Perturbation` (the recorded action is the commanded one).
    """
    from dm_control import suite
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    gen = torch.Generator().manual_seed(seed)
    probs = torch.as_tensor(
        [1.0] * len(behaviours) if weights is None else list(weights), dtype=torch.float64
    )

    def flat(ts) -> np.ndarray:
        return np.concatenate([ts.observation["position"], ts.observation["velocity"]])

    chunks = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            b = behaviours[_draw(probs, gen)]
            env = suite.load("cartpole", "swingup", task_kwargs={"random": seed + e})
            rng = _episode_rng(perturb, seed + e)
            ts = _perturbed_reset(env, perturb, rng)
            obs, acts, rews, last = [flat(ts)], [], [], False
            for _ in range(max_steps):
                o = torch.as_tensor(obs[-1], dtype=torch.float32).unsqueeze(0)
                a = b(TensorDict(observation=o, batch_size=[1])).get("action")[0]
                acts.append(a)
                ts = _perturbed_step(env, a.numpy().astype(np.float64), perturb, rng)
                obs.append(flat(ts))
                rews.append(float(ts.reward or 0.0))
                if ts.last():
                    last = True
                    break
            n = len(acts)
            o = torch.as_tensor(np.stack(obs), dtype=torch.float32)
            steps = torch.arange(n + 1).unsqueeze(-1)
            false = torch.zeros(n, 1, dtype=torch.bool)
            trunc = false.clone()
            trunc[-1] = last or n == max_steps  # time limit (dm-control's or the cap)
            init = false.clone()
            init[0] = True
            chunks.append(
                TensorDict(
                    {
                        "observation": o[:-1],
                        "action": torch.stack(acts),
                        "step_count": steps[:-1],
                        "is_init": init,
                        "done": false.clone(),
                        "terminated": false.clone(),
                        "truncated": false.clone(),
                        ("next", "observation"): o[1:],
                        ("next", "reward"): torch.tensor(rews, dtype=torch.float32).unsqueeze(-1),
                        ("next", "done"): trunc.clone(),
                        ("next", "terminated"): false.clone(),
                        ("next", "truncated"): trunc,
                        ("next", "step_count"): steps[1:],
                        ("next", "is_init"): false.clone(),
                    },
                    batch_size=[n],
                )
            )
    # torch.cat takes TensorDicts (`__torch_function__`); its stubs name tensors only.
    data = torch.cat(chunks, 0)  # type: ignore[arg-type]
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    rb.extend(data)
    return rb


def _policy_actions(policy: TensorDictModuleBase, obs: torch.Tensor) -> torch.Tensor:
    td = TensorDict(observation=obs, batch_size=obs.shape[:1])
    return policy(td).get("action")


def true_values_dmc(
    policies: Sequence[TensorDictModuleBase],
    *,
    episodes: int,
    max_steps: int,
    gamma: float,
    seed: int,
    paired: bool = False,
    chunk: int | None = None,
    perturb: Perturbation | None = None,
) -> np.ndarray:
    """Discounted returns `(K, episodes)` of each policy on raw dm-control cartpole swingup.

    Every policy runs on its own `episodes` raw `dm_control` environments, all
    stepped in lockstep, so each step is one batched call per policy. The
    observation is `concat(position, velocity)` in float32, as
    `CatTensors` + `DoubleToFloat` give through TorchRL. Episode `e` of policy
    `i` runs on the task seeded `seed + 1000 i + e`, or `seed + e` for every
    policy with `paired=True` (the same initial states for all candidates, so
    differences between them are not noise of the draw). At most `chunk`
    episodes per policy are simulated at once (each simulator holds ~12 MB;
    None: all of them), with the same seeds as in one batch (returns equal up to the
    rounding of differently batched policy calls). With `perturb`, the task is
    the stochastic one of :class:`Perturbation`, its draws seeded by the task
    seed (paired episodes share them).
    """
    if chunk is not None and episodes > chunk:
        return np.concatenate(
            [
                _true_values_dmc(policies, range(e, min(e + chunk, episodes)), max_steps, gamma,
                                 seed, paired, perturb)
                for e in range(0, episodes, chunk)
            ],
            axis=1,
        )  # fmt: skip
    return _true_values_dmc(policies, range(episodes), max_steps, gamma, seed, paired, perturb)


def _true_values_dmc(
    policies, episode_ids, max_steps, gamma, seed, paired, perturb=None
) -> np.ndarray:
    from dm_control import suite

    k = len(policies)
    episodes = len(episode_ids)
    task_seeds = [[seed + (0 if paired else 1000 * i) + e for e in episode_ids] for i in range(k)]
    envs = [
        [suite.load("cartpole", "swingup", task_kwargs={"random": s}) for s in row]
        for row in task_seeds
    ]
    rngs = [[_episode_rng(perturb, s) for s in row] for row in task_seeds]
    steps = [
        [_perturbed_reset(env, perturb, rng) for env, rng in zip(row, rrow, strict=True)]
        for row, rrow in zip(envs, rngs, strict=True)
    ]
    returns = np.zeros((k, episodes))
    alive = np.ones((k, episodes), dtype=bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(max_steps):
            disc = gamma**t
            for i, policy in enumerate(policies):
                obs = np.stack(
                    [
                        np.concatenate([ts.observation["position"], ts.observation["velocity"]])
                        for ts in steps[i]
                    ]
                )
                act = _policy_actions(policy, torch.as_tensor(obs, dtype=torch.float32)).numpy()
                for e, env in enumerate(envs[i]):
                    if not alive[i, e]:
                        continue
                    ts = _perturbed_step(env, act[e].astype(np.float64), perturb, rngs[i][e])
                    steps[i][e] = ts
                    returns[i, e] += disc * float(ts.reward or 0.0)
                    if ts.last():
                        alive[i, e] = False
            if not alive.any():
                break
    return returns


def true_values_gym(
    policies: Sequence[TensorDictModuleBase],
    *,
    episodes: int,
    max_steps: int,
    gamma: float,
    seed: int,
) -> np.ndarray:
    """Discounted returns `(K, episodes)` of each policy on gymnasium's vectorised CartPole-v1."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    k = len(policies)
    venv = CartPoleVectorEnv(num_envs=k * episodes, max_episode_steps=max_steps)
    obs, _ = venv.reset(seed=seed)
    returns = np.zeros(k * episodes)
    alive = np.ones(k * episodes, dtype=bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(max_steps):
            o = torch.as_tensor(obs, dtype=torch.float32).reshape(k, episodes, -1)
            act = torch.cat(
                [_policy_actions(p, o[i]).reshape(episodes) for i, p in enumerate(policies)]
            )
            obs, rew, term, trunc, _ = venv.step(act.numpy().astype(np.int64))
            returns += np.where(alive, gamma**t * rew, 0.0)
            alive &= ~(term | trunc)
            if not alive.any():
                break
    venv.close()
    return returns.reshape(k, episodes)


def summarise(returns: np.ndarray) -> tuple[list[float], list[float]]:
    """Mean and standard error over episodes, per policy."""
    n = returns.shape[1]
    mean = returns.mean(1)
    se = returns.std(1, ddof=1) / math.sqrt(n) if n > 1 else np.zeros_like(mean)
    return mean.tolist(), se.tolist()
