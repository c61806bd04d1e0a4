"""Raw simulators of the suite's tasks: behaviour datasets and paired true-value episodes.

Private helpers of :mod:`torchrl_aops.integrations.zoo.suite`. A task is
stepped on its raw simulator (``dm_control.suite`` or ``gymnasium``), which
is several times faster than TorchRL's per-step env machinery, and the data
it writes has the keys, dtypes and shapes of a TorchRL rollout of
``build_env(task.env)`` with ``StepCounter`` and ``InitTracker``:
dm-control's observation entries concatenated in sorted key order as float32
(``CatTensors`` sorts its keys), gymnasium's discrete actions as int64
indices (``categorical_action_encoding=True``).

True values are measured with every candidate's episodes stepped in
lockstep, one batched policy call per candidate per step; episode ``e`` of
every candidate runs from the same seed (paired episodes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ExplorationType, set_exploration_type


class DmcSim:
    """One dm-control episode on the task seeded `seed`, with optional actuator noise.

    The actuator adds Gaussian noise of sd `action_noise` to every commanded
    action (the sum clamped to `[-1, 1]`), drawn from a generator seeded by
    `seed`, so paired episodes meet the same noise.
    """

    def __init__(self, domain: str, task: str, seed: int, action_noise: float = 0.0) -> None:
        from dm_control import suite

        self.env = suite.load(domain, task, task_kwargs={"random": seed})
        self.noise = float(action_noise)
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """The next episode is that of a simulator loaded with `seed` (loading one costs
        ~0.2 s; a reset of the same physics with the task's generator re-seeded is the same
        episode)."""
        self.env.task._random = np.random.RandomState(seed)
        self.rng = np.random.default_rng([seed, 0x5EED]) if self.noise else None

    @staticmethod
    def flat(observation) -> np.ndarray:
        return np.concatenate([np.ravel(observation[k]) for k in sorted(observation)])

    def reset(self) -> np.ndarray:
        return self.flat(self.env.reset().observation)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """`(observation, reward, last, terminated)`; dm-control tasks end by time only."""
        action = np.asarray(action, dtype=np.float64)
        if self.rng is not None:
            action = np.clip(action + self.noise * self.rng.standard_normal(action.shape), -1, 1)
        ts = self.env.step(action)
        return self.flat(ts.observation), float(ts.reward or 0.0), bool(ts.last()), False


class GymSim:
    """One gymnasium episode from `reset(seed=seed)`; with `action_flip`, the env executes a
    uniformly random action instead of the commanded one with that probability (slippery
    controls, drawn from a generator seeded by `seed`)."""

    def __init__(self, env_id: str, seed: int, action_flip: float = 0.0) -> None:
        import gymnasium

        self.env = gymnasium.make(env_id)
        self.flip = float(action_flip)
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """The next episode starts from `reset(seed=seed)`."""
        self.seed = seed
        self.rng = np.random.default_rng([seed, 0xF11F]) if self.flip else None

    def reset(self) -> np.ndarray:
        obs, _ = self.env.reset(seed=self.seed)
        return np.asarray(obs, dtype=np.float32)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool]:
        a = int(action)
        if self.rng is not None and self.rng.random() < self.flip:
            from gymnasium.spaces import Discrete

            space = self.env.action_space
            assert isinstance(space, Discrete), "GymSim drives discrete-action envs (`int(action)`)"
            a = int(self.rng.integers(space.n))
        obs, reward, term, trunc, _ = self.env.step(a)
        return np.asarray(obs, dtype=np.float32), float(reward), bool(term or trunc), bool(term)


SimFactory = Callable[[int], "DmcSim | GymSim"]


def _draw(probs: torch.Tensor, gen: torch.Generator) -> int:
    return int(torch.multinomial(probs, 1, generator=gen))


def collect_episodes(
    make_sim: SimFactory,
    behaviours: Sequence[Callable[[TensorDictBase], TensorDictBase]],
    *,
    episodes: int,
    max_steps: int,
    seed: int,
    weights: Sequence[float],
    discrete: bool,
):
    """`episodes` episodes (episode `e` on the sim seeded `seed + e`), each with a behaviour
    drawn with probability proportional to `weights`, as a TorchRL replay buffer."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    gen = torch.Generator().manual_seed(seed)
    probs = torch.as_tensor(list(weights), dtype=torch.float64)
    chunks = []
    sim = None
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for e in range(episodes):
            b = behaviours[_draw(probs, gen)]
            sim = make_sim(seed + e) if sim is None else sim
            sim.reseed(seed + e)
            obs, acts, rews = [sim.reset()], [], []
            terminated = last = False
            for _ in range(max_steps):
                o = torch.as_tensor(obs[-1], dtype=torch.float32).unsqueeze(0)
                a = b(TensorDict(observation=o, batch_size=[1])).get("action")[0]
                acts.append(a)
                o2, r, last, terminated = sim.step(a.numpy())
                obs.append(o2)
                rews.append(r)
                if last:
                    break
            chunks.append(_episode_td(obs, acts, rews, terminated, last or len(acts) == max_steps))
    # torch.cat takes TensorDicts (`__torch_function__`); its stubs name tensors only.
    data: TensorDictBase = torch.cat(chunks, 0)  # type: ignore[arg-type, assignment]
    if discrete:
        data.set("action", data.get("action").long())
    rb = ReplayBuffer(storage=LazyTensorStorage(data.shape[0]))
    rb.extend(data)
    return rb


def _episode_td(obs, acts, rews, terminated: bool, ended: bool) -> TensorDict:
    n = len(acts)
    o = torch.as_tensor(np.stack(obs), dtype=torch.float32)
    steps = torch.arange(n + 1).unsqueeze(-1)
    false = torch.zeros(n, 1, dtype=torch.bool)
    term = false.clone()
    term[-1] = terminated
    trunc = false.clone()
    trunc[-1] = ended and not terminated  # a time limit (the task's or the cap)
    init = false.clone()
    init[0] = True
    return TensorDict(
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
            ("next", "done"): term | trunc,
            ("next", "terminated"): term,
            ("next", "truncated"): trunc,
            ("next", "step_count"): steps[1:],
            ("next", "is_init"): false.clone(),
        },
        batch_size=[n],
    )


def paired_returns(
    make_sim: SimFactory,
    policies: Sequence[TensorDictModuleBase],
    *,
    episodes: int,
    max_steps: int,
    gamma: float,
    seed: int,
    chunk: int,
    on_chunk: Callable[[int], None] | None = None,
) -> np.ndarray:
    """Discounted returns `(K, episodes)`: episode `e` of every policy on the sim seeded
    `seed + e`, `chunk` episodes of every policy simulated at once (one batched call per
    policy per step); `on_chunk(done)` after each chunk (progress)."""
    parts = []
    pool = [[make_sim(seed + e) for e in range(min(chunk, episodes))] for _ in policies]
    for start in range(0, episodes, chunk):
        ids = range(start, min(start + chunk, episodes))
        sims = [row[: len(ids)] for row in pool]
        for row in sims:
            for sim, e in zip(row, ids, strict=True):
                sim.reseed(seed + e)
        parts.append(_lockstep(sims, policies, max_steps, gamma))
        if on_chunk is not None:
            on_chunk(ids.stop)
    return np.concatenate(parts, axis=1)


def _lockstep(sims, policies, max_steps, gamma) -> np.ndarray:
    k, n = len(policies), len(sims[0])
    obs = [np.stack([s.reset() for s in row]) for row in sims]
    returns = np.zeros((k, n))
    alive = np.ones((k, n), dtype=bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(max_steps):
            for i, policy in enumerate(policies):
                o = torch.as_tensor(obs[i], dtype=torch.float32)
                act = policy(TensorDict(observation=o, batch_size=[n])).get("action").numpy()
                for e, sim in enumerate(sims[i]):
                    if not alive[i, e]:
                        continue
                    o2, r, last, _ = sim.step(act[e])
                    obs[i][e] = o2
                    returns[i, e] += gamma**t * r
                    alive[i, e] = not last
            if not alive.any():
                break
    return returns
