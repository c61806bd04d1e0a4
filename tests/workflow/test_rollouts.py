"""Tests for torchrl_aops.workflow.rollouts on tiny real envs (env names: tests/integrations)."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import OneHotCategorical, ProbabilisticActor
from torchrl_aops.integrations.envs import build_env, env_factory

from torchrl_aops.workflow.rollouts import EpisodeResult, RolloutRunner, discounted_return

torch.set_num_threads(1)


def pendulum_policy(seed: int) -> TensorDictModule:
    torch.manual_seed(seed)
    return TensorDictModule(
        nn.Sequential(nn.Linear(3, 1), nn.Tanh()), in_keys=["observation"], out_keys=["action"]
    )


def cartpole_actor(seed: int) -> ProbabilisticActor:
    torch.manual_seed(seed)
    spec = GymEnv("CartPole-v1").action_spec
    logits = TensorDictModule(nn.Linear(4, 2), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(
        logits,
        in_keys=["logits"],
        out_keys=["action"],
        distribution_class=OneHotCategorical,
        spec=spec,
    )


def hand_discounted(rewards, gamma):
    total, discount = 0.0, 1.0
    for r in rewards:
        total += discount * float(r)
        discount *= gamma
    return total


def reference_rollout(name, policy, seed, max_steps):
    env = build_env(name)
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        return env.rollout(max_steps, policy, break_when_any_done=True)


@pytest.mark.parametrize("gamma", [0.99, 0.9, 1.0])
def test_discounted_return_matches_hand_computation_pendulum(gamma):
    policy = pendulum_policy(0)
    runner = RolloutRunner(env_factory("gymnasium:Pendulum-v1"), gamma=gamma, max_steps=60)
    result = runner.run(policy, seed=3)
    runner.close()
    rewards = (
        reference_rollout("gymnasium:Pendulum-v1", policy, 3, 60)["next", "reward"]
        .reshape(-1)
        .tolist()
    )
    assert len(rewards) == 60 == result.length
    assert result.discounted_return == pytest.approx(
        hand_discounted(rewards, gamma), rel=1e-9, abs=1e-9
    )
    assert result.undiscounted_return == pytest.approx(sum(rewards), rel=1e-9)
    assert result.seed == 3 and result.truncated and result.wall_time > 0
    assert discounted_return(torch.tensor(rewards).unsqueeze(-1), gamma) == pytest.approx(
        hand_discounted(rewards, gamma)
    )


def test_cartpole_closed_form_determinism_and_seeds():
    actor = cartpole_actor(1)
    runner = RolloutRunner("gymnasium:CartPole-v1")  # gamma=0.99, runs to termination
    torch.manual_seed(123)
    a = runner.run(actor, seed=7)
    torch.manual_seed(456)  # deterministic exploration: the torch RNG must not matter
    b = runner.run(actor, seed=7)
    runner.close()
    assert a.discounted_return == b.discounted_return and a.length == b.length
    # CartPole pays 1 per step: the discounted return is a geometric sum
    assert a.undiscounted_return == a.length
    assert a.discounted_return == pytest.approx((1 - 0.99**a.length) / (1 - 0.99), rel=1e-12)
    assert not a.truncated  # the pole fell
    ref = reference_rollout("gymnasium:CartPole-v1", actor, 7, 1000)
    assert ref.shape[0] == a.length


def test_evaluator_thread_backend_agrees_with_rollout_and_run_many():
    policies = [pendulum_policy(k) for k in range(3)]
    requests = [(policies[k], seed) for k, seed in ((0, 0), (1, 1), (2, 2), (0, 1))]
    factory = env_factory("gymnasium:Pendulum-v1")
    with RolloutRunner(factory, max_steps=40) as plain:
        expected = [plain.run(p, s) for p, s in requests]
    with RolloutRunner(factory, max_steps=40, backend="evaluator") as evaluator:
        got = [evaluator.run(p, s) for p, s in requests]  # first episode included
    for e, g in zip(expected, got, strict=False):
        assert g.discounted_return == pytest.approx(e.discounted_return, rel=1e-9)
        assert (g.length, g.seed) == (e.length, e.seed)
    with RolloutRunner(factory, max_steps=40, backend="evaluator", num_workers=2) as parallel:
        results = dict(parallel.run_many(requests))
        assert sorted(results) == [0, 1, 2, 3]
        for i, e in enumerate(expected):
            assert results[i].discounted_return == pytest.approx(e.discounted_return, rel=1e-9)
        with pytest.raises(ValueError, match="share one architecture"):
            parallel.run(
                TensorDictModule(
                    nn.Linear(3, 1, bias=False), in_keys=["observation"], out_keys=["action"]
                ),
                0,
            )
    with RolloutRunner(factory, max_steps=40, num_workers=2) as threads:
        results = dict(threads.run_many(requests))
        assert [results[i].discounted_return for i in range(4)] == [
            e.discounted_return for e in expected
        ]


def test_run_many_draws_requests_only_when_a_worker_is_free():
    policies = [pendulum_policy(k) for k in range(3)]
    seen, drawn_after = [], []

    def requests():
        for i in range(6):
            drawn_after.append(len(seen))  # results the caller had when request i was drawn
            yield policies[i % 3], i

    with RolloutRunner(env_factory("gymnasium:Pendulum-v1"), max_steps=20, num_workers=2) as r:
        for i, res in r.run_many(requests()):
            seen.append(i)
            assert res.seed == i
    assert sorted(seen) == list(range(6))
    # two start at once; every later request waits for one more finished episode
    assert drawn_after == [0, 0, 1, 2, 3, 4]


@pytest.mark.slow
def test_evaluator_process_backend_is_seeded():
    factory = env_factory("gymnasium:Pendulum-v1")
    policy = pendulum_policy(0)
    with RolloutRunner(factory, max_steps=30) as plain:
        expected = [plain.run(policy, s) for s in (5, 6)]
    with RolloutRunner(
        factory, max_steps=30, backend="evaluator", evaluator_backend="process"
    ) as runner:
        got = [runner.run(policy, s) for s in (5, 6)]
    assert [g.discounted_return for g in got] == pytest.approx(
        [e.discounted_return for e in expected], rel=1e-9
    )


def test_bad_arguments():
    factory = env_factory("gymnasium:Pendulum-v1")
    with pytest.raises(ValueError, match=r"Expected `gamma` in \[0, 1\], got 1.5"):
        RolloutRunner(factory, gamma=1.5)
    with pytest.raises(
        ValueError, match="Expected `backend` to be one of 'thread', 'process', .*got 'slurm'"
    ):
        RolloutRunner(factory, backend="slurm")
    with pytest.raises(TypeError, match="Expected `backend` to be a name .* got int"):
        RolloutRunner(factory, backend=3)
    with pytest.raises(ValueError, match="Expected no `backend_options` for backend='thread'"):
        RolloutRunner(factory, backend_options={"address": "auto"})
    with pytest.raises(ValueError, match="Expected `num_workers` to be a positive int, got 0"):
        RolloutRunner(factory, num_workers=0)
    with pytest.raises(
        ValueError, match="Expected `max_steps` to be a positive int or None, got 0"
    ):
        RolloutRunner(factory, max_steps=0)
    with pytest.raises(TypeError, match="Expected `env_factory` to be a zero-argument callable"):
        RolloutRunner(3)
    runner = RolloutRunner(factory, max_steps=5)
    with pytest.raises(ValueError, match="Expected `seed` to be a non-negative int, got -1"):
        runner.run(pendulum_policy(0), -1)
    runner.close()
    with pytest.raises(ValueError, match="RolloutRunner is closed"):
        runner.run(pendulum_policy(0), 0)
    evaluator = RolloutRunner(factory, max_steps=5, backend="evaluator")
    with pytest.raises(
        TypeError, match="Expected `policy` to be an nn.Module for backend='evaluator'"
    ):
        evaluator.run(lambda td: td, 0)
    evaluator.close()
    assert EpisodeResult(1.0, 2.0, 3, 4, 0.5).to_dict()["length"] == 3


def test_threads_refill_a_free_worker_before_a_slow_episode_ends():
    """Uneven episodes: each request past the first two is drawn as one more result arrives."""
    import threading
    import time

    policy = cartpole_actor(0)
    consumed, drawn_after = [], []
    slow = threading.Event()

    class SlowFirst:
        def __init__(self, inner):
            self.inner = inner

        def __call__(self, td):
            if not slow.is_set():
                slow.set()
                time.sleep(3.0)
            return self.inner(td)

    def requests():
        yield SlowFirst(policy), 100
        for seed in range(1, 6):
            drawn_after.append(len(consumed))
            yield policy, seed

    with RolloutRunner("gymnasium:CartPole-v1", max_steps=50, num_workers=2) as runner:
        for i, res in runner.run_many(requests()):
            consumed.append((i, res.seed))
    assert consumed[-1] == (0, 100)
    assert drawn_after == [0, 1, 2, 3, 4]


def test_evaluator_adapter_is_pinned_to_the_torchrl_range_it_was_checked_on():
    """The one adapter to Evaluator internals: fail loudly when TorchRL moves them."""
    import tomllib
    from pathlib import Path

    import torchrl
    from packaging.version import Version
    from torchrl.collectors import Evaluator

    from torchrl_aops.workflow import _evaluator

    low, high = _evaluator.EVALUATOR_CHECKED_TORCHRL
    assert Version(low) <= Version(torchrl.__version__.split("+")[0]) < Version(high)
    pyproject = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    assert f"torchrl>={low},<{high}" in pyproject["project"]["dependencies"]
    env = GymEnv("CartPole-v1")
    evaluator = Evaluator(env, RandomPolicyForTest(env), num_trajectories=1, max_steps=5)
    try:
        collector = _evaluator._evaluator_collector(evaluator, build=True)
        assert callable(collector.set_seed)
    finally:
        evaluator.shutdown()

    class Moved:
        _backend = object()

    with pytest.raises(RuntimeError, match=r"checked on torchrl >=0\.14,<0\.16"):
        _evaluator._evaluator_collector(Moved(), build=True)


def RandomPolicyForTest(env):
    from torchrl.envs.utils import RandomPolicy

    return RandomPolicy(env.action_spec)
