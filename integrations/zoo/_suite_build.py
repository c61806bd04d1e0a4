"""How a suite zoo is built: the behaviour from a short online run, and the offline sweep.

Private helpers of :mod:`torchrl_aops.integrations.zoo.suite`'s
:func:`~torchrl_aops.integrations.zoo.suite.build_suite_zoo`: a task's raw simulator, its
policy config, the online run whose snapshots give the good and the poor noisy behaviour,
and the candidates' training runs on the dataset.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from ._offline_training import train_bc_discrete, train_dqn_offline
from ._suite_tasks import SuiteTask
from ._tasks import DmcSim, GymSim, paired_returns
from ._training import TrainConfig, train_dqn, train_td3
from .offline import run_plan, train_sweep
from .snapshots import GAMMA, make_named_env, make_policy


def _sim_factory(task: SuiteTask) -> Callable[[int], Any]:
    from ..envs import parse_env_name

    lib, args = parse_env_name(task.env)
    if lib == "gymnasium":
        return functools.partial(GymSim, args[0], action_flip=task.action_noise)
    domain, dmc_task = args  # dm_control: `(domain, task)`
    return functools.partial(DmcSim, domain, dmc_task, action_noise=task.action_noise)


def _policy_config(task: SuiteTask, env) -> dict[str, Any]:
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    if task.discrete:
        n = int(env.action_spec.space.n)
        return {"type": "dqn_qvalue", "obs_dim": obs_dim, "n_actions": n, "hidden": [*task.hidden]}
    a = int(env.action_spec.shape[-1])
    return {"type": "td3_actor", "obs_dim": obs_dim, "action_dim": a, "hidden": [*task.hidden]}


def _online_snapshots(task: SuiteTask, pconfig: dict, seed: int) -> list[tuple[int, dict]]:
    """The short online run whose snapshots become the behaviour (frame 0 included)."""
    from torchrl.modules import MLP, ValueOperator

    fpb = min(500 if not task.discrete else 100, task.snapshot_every)
    cfg = TrainConfig(
        seeds=1,
        total_frames=task.online_frames,
        init_random_frames=max(fpb, task.online_frames // 10),
        frames_per_batch=fpb,
        updates_per_batch=fpb // 2,
        snapshot_every=task.snapshot_every,
        batch_size=256 if task.online_frames > 1000 else 32,
        lr=1e-3,
        hidden=task.hidden,
        max_steps=task.max_steps,
        dataset_episodes=0,
        eval_episodes=0,
    )
    env_fn = lambda: make_named_env(task.env, seed=seed, max_steps=task.max_steps)  # noqa: E731
    actor = lambda: make_policy(pconfig)  # noqa: E731
    if task.discrete:
        return train_dqn(env_fn, actor, cfg, seed=seed)
    d_in = pconfig["obs_dim"] + pconfig["action_dim"]
    qnet = lambda: ValueOperator(  # noqa: E731
        MLP(in_features=d_in, out_features=1, num_cells=list(task.hidden)),
        in_keys=["observation", "action"],
    )
    return train_td3(env_fn, actor, qnet, cfg, seed=seed)


def _noisy(policy, task: SuiteTask, n_actions: int | None, gen: torch.Generator):
    sigma = task.behaviour_noise

    def act(td: TensorDictBase) -> TensorDictBase:
        a = policy(td).get("action")
        if n_actions is None:
            return td.set("action", (a + sigma * torch.randn(a.shape, generator=gen)).clamp(-1, 1))
        flip = torch.rand(a.shape, generator=gen) < sigma
        return td.set(
            "action", torch.where(flip, torch.randint(n_actions, a.shape, generator=gen), a)
        )

    return act


def _behaviours(task: SuiteTask, pconfig: dict, seed: int, say) -> tuple[list, dict[str, Any]]:
    """The good and the poor noisy behaviour from a short online run, and their description."""
    t = time.perf_counter()
    snaps = _online_snapshots(task, pconfig, seed)
    policies = []
    for _, state in snaps:
        p = make_policy(pconfig)
        p.load_state_dict(state)
        policies.append(p.eval())
    n_eval = min(3, task.eval_episodes)
    values = paired_returns(_sim_factory(task), policies, episodes=n_eval,
                            max_steps=task.max_steps, gamma=GAMMA, seed=seed + 50_000,
                            chunk=n_eval).mean(1)  # fmt: skip
    good = int(values.argmax())
    target = values.min() + task.poor_quantile * (values.max() - values.min())
    poor = int(np.abs(values - target).argmin())
    say(
        f"online run of {task.online_frames} frames and its {len(snaps)} snapshots' values "
        f"({values.min():.2f}..{values.max():.2f}) in {time.perf_counter() - t:.1f}s"
    )
    gen = torch.Generator().manual_seed(seed + 7)
    n = pconfig.get("n_actions")
    behaviours = [_noisy(policies[good], task, n, gen), _noisy(policies[poor], task, n, gen)]
    info = {
        "online": "dqn" if task.discrete else "td3",
        "snapshot_frames": [f for f, _ in snaps],
        "snapshot_values": values.tolist(),
        "good_frames": snaps[good][0],
        "good_value": float(values[good]),
        "poor_frames": snaps[poor][0],
        "poor_value": float(values[poor]),
        "good_fraction": task.good_fraction,
        "noise": task.behaviour_noise,
    }
    return behaviours, info


def _discrete_sweep(data, task: SuiteTask, pconfig: dict, seed: int, say, name: str):
    make_qnet = lambda: make_policy(pconfig)  # noqa: E731
    common: dict[str, Any] = {"steps": task.steps, "batch_size": task.batch_size, "lr": task.lr}
    plan: list[tuple[str, str, dict[str, Any], Callable[[int], list]]] = []
    if task.bc:
        plan.append(
            ("bc", "bc", {}, lambda s: train_bc_discrete(data, make_qnet, seed=s, **common))
        )
    for w in task.cql:
        run = lambda s, w=w: train_dqn_offline(  # noqa: E731
            data, make_qnet, cql_weight=w, gamma=GAMMA, seed=s, **common
        )
        label = "dqn" if w == 0 else f"cql_weight{w:g}"
        plan.append((label, "dqn" if w == 0 else "cql", {"cql_weight": w}, run))
    return run_plan(plan, seed, say, name)


def _train(data, task: SuiteTask, pconfig: dict, seed: int, say, name: str) -> list[tuple]:
    if task.discrete:
        return _discrete_sweep(data, task, pconfig, seed, say, name)
    sweep = {"bc": task.bc, "td3bc_alphas": task.td3bc_alphas, "iql": task.iql, "cql": task.cql}
    common = {"steps": task.steps, "batch_size": task.batch_size, "lr": task.lr}
    return train_sweep(data, sweep, common, obs_dim=pconfig["obs_dim"],
                       action_dim=pconfig["action_dim"], hidden=task.hidden, seed=seed, say=say,
                       name=name)  # fmt: skip
