"""Tests for torchrl_aops.integrations.ray: a real local Ray cluster, real CartPole episodes."""

from __future__ import annotations

import time

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import GymEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from torchrl_aops.workflow.rollouts import RolloutRunner

ray = pytest.importorskip("ray", reason="the `ray` extra is not installed")
# A Ray cluster of its own, and deadlines (hung workers, a driver killed mid-run): alone.
pytestmark = pytest.mark.serial

torch.set_num_threads(1)
ENV = "gymnasium:CartPole-v1"


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def actor(seed: int) -> ProbabilisticActor:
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


def local_returns(policies, requests):
    with RolloutRunner(ENV, gamma=0.99, max_steps=200) as runner:
        return [runner.run(policies[k], seed).discounted_return for k, seed in requests]


def test_ray_returns_equal_local_returns_and_policies_ship_once(cluster):
    policies = [actor(i) for i in range(3)]
    requests = [(k % 3, 10 + k) for k in range(8)]
    expected = local_returns(policies, requests)
    with RolloutRunner(ENV, gamma=0.99, max_steps=200, num_workers=2, backend="ray") as runner:
        got = dict(runner.run_many((policies[k], s) for k, s in requests))
        stats = runner._plugin.worker_stats()
        single = runner.run(policies[0], 10)
    assert [got[i].discounted_return for i in range(len(requests))] == expected
    assert [got[i].seed for i in range(len(requests))] == [s for _, s in requests]
    assert single.discounted_return == expected[0]
    assert sum(s["episodes"] for s in stats) == len(requests)
    assert len({s["pid"] for s in stats}) == 2  # two actor processes
    assert all(s["policies_fetched"] <= 3 for s in stats)  # once per candidate and actor


def test_a_free_worker_is_refilled_before_a_slow_episode_ends(cluster):
    policy = actor(0)
    consumed = []
    drawn_after = []  # results received when each request was drawn

    def requests():
        for j, seed in enumerate([100, 1, 2, 3, 4, 5]):
            drawn_after.append(len(consumed))
            yield policy, seed
            assert j < 6

    runner = RolloutRunner(
        ENV,
        max_steps=50,
        num_workers=2,
        backend="ray",
        backend_options={"delays": {100: 6.0}},
    )
    try:
        for i, res in runner.run_many(requests()):
            consumed.append((i, res.seed))
    finally:
        runner.close()
    # request 0 (slow) was running while the other worker went through the rest
    assert [seed for _, seed in consumed][-1] == 100
    assert sorted(i for i, _ in consumed) == list(range(6))
    # each request past the first two was drawn right after one more result arrived
    assert drawn_after == [0, 0, 1, 2, 3, 4]


def _run_all(runner, policies, requests, kill_first=False):
    got, killed = {}, False
    try:
        for i, res in runner.run_many((policies[k], s) for k, s in requests):
            assert i not in got  # each episode is reported once
            got[i] = res
            if kill_first and not killed:
                # kill a worker mid-run: whatever it runs (or runs next) is re-queued
                ray.kill(runner._plugin.actors[0], no_restart=True)
                killed = True
    finally:
        runner.close()
    return got


@pytest.mark.slow  # a worker killed, one hung
@pytest.mark.parametrize("fault", ["killed", "hung"])
def test_killed_and_hung_workers_rerun_their_episode_with_the_same_seed(cluster, fault):
    policies = [actor(i) for i in range(2)]
    requests = [(k % 2, 40 + k) for k in range(8)]
    expected = local_returns(policies, requests)
    # "hung": seed 43 sleeps 60 s on its first attempt and the 4 s timeout retries it;
    # 44 is slow (2 s) but within the timeout
    # "killed": every first attempt takes 3 s, so the kill (asynchronous in Ray) lands mid-episode
    if fault == "hung":
        options = {"episode_timeout": 4.0, "delays": {43: 60.0, 44: 2.0}}
    else:
        options = {"delays": {s: 3.0 for _, s in requests}}
    runner = RolloutRunner(
        ENV, gamma=0.99, max_steps=200, num_workers=2, backend="ray", backend_options=options
    )
    backend = runner._plugin
    got = _run_all(runner, policies, requests, kill_first=fault == "killed")
    assert sorted(got) == list(range(len(requests)))
    assert [got[i].discounted_return for i in range(len(requests))] == expected
    assert [got[i].seed for i in range(len(requests))] == [s for _, s in requests]
    assert backend.restarts == len(backend.retried_seeds) >= 1
    if fault == "hung":
        assert backend.retried_seeds == [43]


def test_a_failing_env_is_an_error_not_a_retry(cluster):
    runner = RolloutRunner(ENV, max_steps=5, num_workers=1, backend="ray")
    try:
        with pytest.raises(ValueError, match="Expected `seed` to be a non-negative int"):
            list(runner.run_many([(actor(0), -1)]))
        with pytest.raises(ValueError, match="Expected `episode_timeout` to be positive"):
            RolloutRunner(ENV, backend="ray", backend_options={"episode_timeout": 0})
    finally:
        runner.close()
    with pytest.raises(ValueError, match="Expected `backend` to be one of 'thread', 'process'"):
        RolloutRunner(ENV, backend="slurm")


@pytest.mark.slow
def test_cli_on_ray_driver_killed_then_resumed_loses_nothing(cluster, tmp_path):
    """`select --backend ray --address ...` killed by SIGKILL, resumed: every episode once."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from aops_helpers import write_checkpoints, write_dataset
    from typer.testing import CliRunner

    from torchrl_aops.workflow.cli import app
    from torchrl_aops.workflow.state.store import StateCorruptError, read_state

    root = Path(__file__).resolve().parents[2]
    write_checkpoints(tmp_path / "ckpt", num=4)
    write_dataset(tmp_path / "data", frames=300)
    out, budget = tmp_path / "out", 16

    def args(extra):
        return [
            "select", str(tmp_path / "ckpt"),
            "--policy-factory", str(root / "tests" / "aops_helpers.py") + ":make_policy",
            "--env", str(root / "tests" / "aops_helpers.py") + ":slow_env",
            "--dataset", str(tmp_path / "data"), "--budget", str(budget), "--out", str(out),
            "--gamma", "0.9", "--num-states", "50", "--max-steps", "25", "--no-progress",
            "--fqe-option", "num_steps=100", "--fqe-option", "hidden_sizes=[16]",
            "--fqe-option", "num_bootstrap=2", "--fqe-option", "min_steps=50",
            "--backend", "ray", "--workers", "2", *extra,
        ]  # fmt: skip

    address = ray.get_runtime_context().gcs_address
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        [sys.executable, "-c", "from torchrl_aops.workflow.cli import main; main()"]
        + args(["--address", address]),
        cwd=root,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            try:
                if len(read_state(out / "state.db")["observations"]) >= 3:
                    break
            except (FileNotFoundError, StateCorruptError, KeyError):
                pass
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = read_state(out / "state.db")["observations"]
    assert 3 <= len(before) < budget
    res = CliRunner().invoke(app, args(["--resume"]))
    assert res.exit_code == 0, res.output
    after = read_state(out / "state.db")["observations"]
    assert len(after) == budget and after[: len(before)] == before
    assert len({o["id"] for o in after}) == budget and len({o["seed"] for o in after}) == budget


# -------------------------------------------- issue 26, case 4: an address that hangs


def _listener():
    """A TCP port that accepts connections and never answers (no Ray behind it)."""
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)
    return sock


@pytest.mark.slow
def test_cli_ray_address_that_nobody_answers_exits_2_naming_it(tmp_path):
    # Failed before the fix: Ray retried for minutes (killed after 129 s), logging another
    # address than the one given. RAY_AUTH_MODE=disabled: Ray then waits instead of
    # refusing at once for want of a token.
    import os
    import subprocess
    import sys
    from pathlib import Path

    from aops_helpers import write_checkpoints, write_dataset

    root = Path(__file__).resolve().parents[2]
    write_checkpoints(tmp_path / "ckpt", num=2)
    write_dataset(tmp_path / "data", frames=300)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAY_AUTH_MODE": "disabled"}
    listener = _listener()
    silent = f"127.0.0.1:{listener.getsockname()[1]}"
    try:
        for address in ("127.0.0.1:1", silent):  # refused; accepted and never answered
            args = [
                "select", str(tmp_path / "ckpt"),
                "--policy-factory", str(root / "tests" / "aops_helpers.py") + ":make_policy",
                "--env", "gymnasium:CartPole-v1", "--dataset", str(tmp_path / "data"),
                "--budget", "2", "--out", str(tmp_path / "out"), "--gamma", "0.9",
                "--num-states", "20", "--max-steps", "10", "--no-progress",
                "--fqe-option", "num_steps=50", "--fqe-option", "hidden_sizes=[8]",
                "--fqe-option", "num_bootstrap=2", "--fqe-option", "min_steps=20",
                "--backend", "ray", "--address", address, "--connect-timeout", "3",
            ]  # fmt: skip
            t = time.monotonic()
            res = subprocess.run(
                [sys.executable, "-m", "torchrl_aops.workflow.cli", *args],
                capture_output=True,
                text=True,
                env=env,
                cwd=root,
                timeout=150,
            )
            assert res.returncode == 2, res.stderr[-2000:]
            line = next(x for x in res.stderr.splitlines() if x.startswith("Error: "))
            assert f"Could not connect to a Ray cluster at --address '{address}' within 3 s" in line
            assert time.monotonic() - t < 150
    finally:
        listener.close()
