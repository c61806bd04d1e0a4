"""MCAP out: episodes recorded on a real simulator read back as the same transitions.

Also: a run killed with SIGKILL leaves a `.partial` file readable up to its last episode.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from aops_helpers import FAST_FQE
from torchrl_aops.integrations.mcap import (
    McapRecorder,
    TruncatedMcapWarning,
    read_mcap,
    read_transitions,
)

from torchrl_aops.workflow.recording import EpisodeRecorder, SelectionRecorder
from torchrl_aops.workflow.rollouts import RolloutRunner

KEYS = [
    "observation",
    "action",
    "is_init",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
]


def pendulum():
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    return TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())


def pendulum_policy(seed: int = 0):
    from tensordict.nn import TensorDictModule

    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


class KeepingRecorder:
    """Records to MCAP and keeps each trajectory: the original buffer to compare against."""

    def __init__(self, inner: McapRecorder) -> None:
        self.inner = inner
        self.trajectories = []

    def record_episode(self, trajectory, result, *, policy) -> None:
        self.trajectories.append(trajectory.clone())
        self.inner.record_episode(trajectory, result, policy=policy)


def messages(path: Path, topic: str) -> list[dict]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def test_protocols():
    assert isinstance(McapRecorder.__new__(McapRecorder), SelectionRecorder)
    with pytest.raises(TypeError, match="`recorder` to have a `record_episode"):
        RolloutRunner(pendulum, recorder=object())


@pytest.mark.slow
def test_round_trip_on_pendulum_transitions_and_fqe_equal(tmp_path):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from torchrl_aops.offline.fqe import FQE

    policy = pendulum_policy()
    path = tmp_path / "rollouts.mcap"
    recorder = McapRecorder(path)
    keeping = KeepingRecorder(recorder)
    assert isinstance(keeping, EpisodeRecorder)
    recorder.add_candidate(policy, name="run_a/checkpoint-6000", checkpoint="/ckpt/a")
    with RolloutRunner(pendulum, gamma=0.9, recorder=keeping) as runner:
        results = [runner.run(policy, seed=s) for s in (1, 2, 3)]
    recorder.close()
    assert path.is_file() and not recorder.partial_path.exists()
    original = torch.cat(keeping.trajectories)  # 3 x 200 steps, the last of each truncated
    assert original.shape == (600,)

    spec = McapRecorder.spec_of("run_a/checkpoint-6000")
    loaded = read_mcap(path, spec)
    td = loaded[:]
    assert td.shape == original.shape
    for key in KEYS:
        a, b = td.get(key), original.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a, b), key

    summaries = messages(path, "/aops/episodes")
    assert [s["seed"] for s in summaries] == [1, 2, 3]
    assert [s["discounted_return"] for s in summaries] == [r.discounted_return for r in results]
    assert {s["candidate"] for s in summaries} == {"run_a/checkpoint-6000"}
    assert {s["checkpoint"] for s in summaries} == {"/ckpt/a"}

    rb = ReplayBuffer(storage=LazyTensorStorage(600))
    rb.extend(original)
    kwargs = {**FAST_FQE, "num_steps": 100}
    v_orig = FQE([policy], gamma=0.9, seed=7, **kwargs).fit(rb).value
    v_mcap = FQE([policy], gamma=0.9, seed=7, **kwargs).fit(loaded).value
    torch.testing.assert_close(v_mcap, v_orig)


KILLED_SCRIPT = r"""
import sys, time, torch
from tensordict import TensorDict
from torchrl_aops.integrations.mcap import McapRecorder
from torchrl_aops.workflow.rollouts import EpisodeResult
rec = McapRecorder(sys.argv[1])
rec.add_candidate("pi", name="a")
for ep in range(1000):
    n = 5
    obs = torch.arange(n * 2, dtype=torch.float32).reshape(n, 2) + 100 * ep
    traj = TensorDict({"observation": obs, "action": torch.ones(n, 1),
        "next": {"observation": obs + 1, "reward": torch.ones(n, 1)}}, [n])
    rec.record_episode(traj, EpisodeResult(5.0, 5.0, n, ep, 0.0, True), policy="pi")
    print(ep, flush=True)
    time.sleep(0.05)
"""


def test_killed_run_leaves_a_readable_partial_file(tmp_path):
    path = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_SCRIPT, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        for _ in range(3):
            assert proc.stdout.readline().strip() != ""
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    time.sleep(0.05)
    partial = path.with_name("run.mcap.partial")
    assert partial.is_file() and not path.exists()
    with pytest.warns(TruncatedMcapWarning):
        td = read_transitions(partial, McapRecorder.spec_of("a"))
    episodes = int(td["episode"].max()) + 1
    assert episodes >= 3
    assert td.shape[0] == 5 * episodes  # every flushed episode is whole
    assert td["observation"][5].tolist() == [100.0, 101.0]


def test_parallel_workers_record_every_episode_whole(tmp_path):
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import RandomPolicy

    policies = [RandomPolicy(GymEnv("CartPole-v1").action_spec) for _ in range(2)]
    path = tmp_path / "par.mcap"
    with McapRecorder(path) as rec:
        for i, p in enumerate(policies):
            rec.add_candidate(p, name=f"cand{i}")
        runner = RolloutRunner(lambda: GymEnv("CartPole-v1"), num_workers=2, recorder=rec)
        with runner:
            results = dict(runner.run_many((policies[s % 2], s) for s in range(6)))
    summaries = messages(path, "/aops/episodes")
    assert sorted(s["seed"] for s in summaries) == list(range(6))
    for s in summaries:
        assert s["candidate"] == f"cand{s['seed'] % 2}"
        assert s["discounted_return"] == results[s["seed"]].discounted_return
    for i in range(2):
        td = read_transitions(path, McapRecorder.spec_of(f"cand{i}", action_dtype="int64"))
        lengths = torch.bincount(td["episode"][:, 0]).tolist()
        assert sorted(lengths) == sorted(results[s].length for s in range(i, 6, 2))
