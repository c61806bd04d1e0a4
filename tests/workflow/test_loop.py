"""Tests for torchrl_aops.workflow.loop: the one suggest -> run -> observe loop."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl_aops.integrations.envs import env_factory

from torchrl_aops.workflow.loop import episode_seed, run_episodes
from torchrl_aops.workflow.rollouts import RolloutRunner


def pendulum_policy(seed: int) -> TensorDictModule:
    torch.manual_seed(seed)
    return TensorDictModule(
        nn.Sequential(nn.Linear(3, 1), nn.Tanh()), in_keys=["observation"], out_keys=["action"]
    )


POLICIES = [pendulum_policy(k) for k in range(3)]


def test_episode_seeds_are_distinct_across_runs():
    seeds = {episode_seed(run, n) for run in range(5) for n in range(1000)}
    assert len(seeds) == 5000
    assert episode_seed(0, 7) == 7 and episode_seed(2, 1) == 2 * 100_003 + 1


@pytest.mark.parametrize("workers", [1, 2])
def test_runs_the_budget_and_records_every_episode(workers):
    chosen, pending_seen, recorded = [], [], []
    seeds = iter(range(100, 200))

    def choose(pending):
        pending_seen.append(sorted(pending))
        k = len(chosen) % 3
        chosen.append(k)
        return k

    factory = env_factory("gymnasium:Pendulum-v1")
    with RolloutRunner(factory, max_steps=10, num_workers=workers) as r:
        n = run_episodes(
            r, POLICIES, budget=7, choose=choose, next_seed=lambda: next(seeds),
            record=lambda k, res: recorded.append((k, res.seed, res.discounted_return)),
        )  # fmt: skip
        # the same policy and seed give the same return as a plain run
        reference = {s: r.run(POLICIES[k], s).discounted_return for k, s, _ in recorded}
    assert n == 7 and len(recorded) == 7
    assert sorted(k for k, _, _ in recorded) == sorted(chosen) == sorted([0, 1, 2] * 2 + [0])
    assert sorted(s for _, s, _ in recorded) == list(range(100, 107))
    assert all(ret == pytest.approx(reference[s], rel=1e-9) for _, s, ret in recorded)
    if workers == 1:
        assert pending_seen == [[]] * 7  # nothing else is running
    else:
        # after the first, every choice sees the one episode still running elsewhere
        assert pending_seen[0] == [] and all(len(p) == 1 for p in pending_seen[1:])


def test_done_episodes_count_towards_the_budget_and_stop_ends_early():
    recorded = []
    seeds = iter(range(1000))
    with RolloutRunner(env_factory("gymnasium:Pendulum-v1"), max_steps=5) as r:
        n = run_episodes(
            r, POLICIES, budget=5, done=3, choose=lambda p: 1, next_seed=lambda: next(seeds),
            record=lambda k, res: recorded.append(k),
        )  # fmt: skip
        assert n == 2 and recorded == [1, 1]
        n = run_episodes(
            r, POLICIES, budget=50, choose=lambda p: 2, next_seed=lambda: next(seeds),
            record=lambda k, res: recorded.append(k), stop=lambda: len(recorded) >= 4,
        )  # fmt: skip
        assert n == 2 and recorded == [1, 1, 2, 2]
        assert run_episodes(
            r, POLICIES, budget=3, done=3, choose=lambda p: 0, next_seed=lambda: 0,
            record=lambda k, res: recorded.append(k),
        ) == 0  # fmt: skip
