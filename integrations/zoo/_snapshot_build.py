"""How a snapshot zoo is built: its budgets, the training runs, the behaviour mixture.

Private helpers of :mod:`torchrl_aops.integrations.zoo.snapshots`'s
:func:`~torchrl_aops.integrations.zoo.snapshots.build_zoo`: the build settings of each zoo
(full and ``fast``), the online training runs whose snapshots are the candidates, and the
perturbed snapshots that write the offline dataset.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_aops._progress import progress_bar

from ._policies import _qnet_for_td3, make_policy
from ._training import (
    TrainConfig,
    collect_dataset,
    collect_dataset_dmc,
    train_dqn,
    train_td3,
)

_BUILD_CONFIGS: dict[tuple[str, bool], TrainConfig] = {
    ("cartpole_swingup", False): TrainConfig(
        seeds=2,
        total_frames=18_000,
        init_random_frames=2_000,
        frames_per_batch=500,
        updates_per_batch=250,
        snapshot_every=1_500,
        batch_size=256,
        lr=1e-3,
        hidden=(64, 64),
        max_steps=1000,
        dataset_episodes=100,
        eval_episodes=5,
        behaviour_noise=(0.05, 0.2, 0.5),
        stage_bias=3.0,
    ),
    ("cartpole_swingup", True): TrainConfig(
        seeds=1,
        total_frames=300,
        init_random_frames=100,
        frames_per_batch=50,
        updates_per_batch=5,
        snapshot_every=50,
        batch_size=32,
        lr=1e-3,
        hidden=(16, 16),
        max_steps=50,
        dataset_episodes=2,
        eval_episodes=2,
    ),
    ("cartpole_v1", False): TrainConfig(
        seeds=2,
        total_frames=24_000,
        init_random_frames=1_000,
        frames_per_batch=100,
        updates_per_batch=50,
        snapshot_every=2_000,
        batch_size=128,
        lr=1e-3,
        hidden=(64, 64),
        max_steps=500,
        dataset_episodes=300,
        eval_episodes=100,
        behaviour_noise=(0.1, 0.3),  # epsilon-greedy epsilons
    ),
    ("cartpole_v1", True): TrainConfig(
        seeds=1,
        total_frames=400,
        init_random_frames=100,
        frames_per_batch=50,
        updates_per_batch=5,
        snapshot_every=100,
        batch_size=32,
        lr=1e-3,
        hidden=(16, 16),
        max_steps=50,
        dataset_episodes=3,
        eval_episodes=3,
        behaviour_noise=(0.1, 0.3),  # epsilon-greedy epsilons
    ),
}


def _policy_config(name: str, hidden) -> dict[str, Any]:
    if name == "cartpole_swingup":
        return {"type": "td3_actor", "obs_dim": 5, "action_dim": 1, "hidden": list(hidden)}
    return {"type": "dqn_qvalue", "obs_dim": 4, "n_actions": 2, "hidden": list(hidden)}


def _behaviours(
    name: str, runs, cfg: TrainConfig, seed: int, env
) -> tuple[list[Callable], list[float]]:
    """Perturbed snapshots: the behaviour mixture that writes the offline dataset.

    Every snapshot of every run (the untrained one included) is perturbed at
    each of ``cfg.behaviour_noise`` (Gaussian action noise for swingup,
    epsilon-greedy for CartPole); snapshot ``j`` of a run of ``J`` gets weight
    ``1 + cfg.stage_bias * j / (J - 1)``, shared among its noise levels, so that
    later snapshots (which reach the upright / long-balancing states) are drawn
    more often. Uniformly random actions take ``cfg.random_fraction`` of the
    probability (at least one uniform share when it is 0). No behaviour is a
    candidate: every one of them is perturbed.

    Returns:
        The behaviours and their relative probabilities.
    """
    gen = torch.Generator().manual_seed(seed + 7)
    config = _policy_config(name, cfg.hidden)
    out: list[Callable[[TensorDictBase], TensorDictBase]] = []
    weights: list[float] = []
    for snapshots in runs:
        n = len(snapshots)
        for j, (_, state) in enumerate(snapshots):
            p = make_policy(config)
            p.load_state_dict(state)
            w = (1.0 + cfg.stage_bias * j / max(1, n - 1)) / len(cfg.behaviour_noise)
            for noise in cfg.behaviour_noise:
                if name == "cartpole_swingup":
                    out.append(_gaussian_behaviour(p, noise, gen))
                else:
                    out.append(_egreedy_behaviour(p, noise, gen))
                weights.append(w)
    spec = env.action_spec
    out.append(lambda td: td.set("action", spec.rand(td.batch_size)))
    if cfg.random_fraction > 0:
        weights.append(cfg.random_fraction / (1.0 - cfg.random_fraction) * sum(weights))
    else:
        weights.append(min(weights) if weights else 1.0)
    return out, weights


def _gaussian_behaviour(policy, sigma: float, gen: torch.Generator):
    def act(td: TensorDictBase) -> TensorDictBase:
        a = policy(td).get("action")
        return td.set("action", (a + sigma * torch.randn(a.shape, generator=gen)).clamp(-1.0, 1.0))

    return act


def _egreedy_behaviour(policy, eps: float, gen: torch.Generator):
    def act(td: TensorDictBase) -> TensorDictBase:
        a = policy(td).get("action")
        flip = torch.rand(a.shape, generator=gen) < eps
        rand = torch.randint(2, a.shape, generator=gen, dtype=a.dtype)
        return td.set("action", torch.where(flip, rand, a))

    return act


def _train_snapshot_runs(name, cfg, env_fn, pconfig, seed, say, progress) -> list:
    """`cfg.seeds` online training runs (TD3 for swingup, DQN for CartPole): their snapshots."""
    runs = []
    total = cfg.seeds * cfg.total_frames
    bar = progress_bar(progress, total, f"{name}: training", columns="count", transient=False)
    with bar as advance:
        on_frames = advance if progress else None
        for r in range(cfg.seeds):
            t = time.perf_counter()
            if name == "cartpole_swingup":
                snaps = train_td3(
                    env_fn,
                    lambda: make_policy(pconfig),
                    lambda: _qnet_for_td3(5, 1, cfg.hidden),
                    cfg,
                    seed=seed + r,
                    on_frames=on_frames,
                )
            else:
                snaps = train_dqn(
                    env_fn, lambda: make_policy(pconfig), cfg, seed=seed + r, on_frames=on_frames
                )
            runs.append(snaps)
            say(
                f"{name}: trained run {r} ({cfg.total_frames} frames) in "
                f"{time.perf_counter() - t:.1f}s"
            )
    return runs


def _snapshot_candidates(runs, pconfig) -> tuple[list[str], list, list[TensorDictModuleBase]]:
    """Names, states and modules of every trained snapshot (frame 0, the untrained net, only
    feeds the behaviour)."""
    names, states = [], []
    for r, snaps in enumerate(runs):
        for frames, state in snaps:
            if frames > 0:
                names.append(f"seed{r}_frames{frames:06d}")
                states.append(state)
    policies = []
    for state in states:
        p = make_policy(pconfig)
        p.load_state_dict(state)
        policies.append(p)
    return names, states, policies


def _snapshot_dataset(name, runs, cfg, env_fn, seed):
    """The offline dataset of a snapshot zoo, from the perturbed-snapshot mixture."""
    env = env_fn()
    behaviours, weights = _behaviours(name, runs, cfg, seed, env)
    kw = {"episodes": cfg.dataset_episodes, "max_steps": cfg.max_steps, "seed": seed + 100}
    if name == "cartpole_swingup":  # the raw simulator: same transitions, ~2x faster
        dataset = collect_dataset_dmc(behaviours, weights=weights, **kw)
    else:
        dataset = collect_dataset(env, behaviours, weights=weights, **kw)
    env.close()
    return dataset
