"""Shared fixtures of the pipeline, CLI, hook and report tests: tiny CartPole policies and data."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

FAST_FQE = {
    "num_steps": 150,
    "hidden_sizes": (16,),
    "num_bootstrap": 2,
    "min_steps": 50,
    "lstd_every": 50,
    "batch_size": 128,
}


def cartpole_run(inputs: Path, out: Path, **overrides) -> dict:
    """`select_checkpoints` keyword arguments of the tiny CartPole run the workflow tests share
    (`inputs` holds `ckpt/` and `data/` from `write_checkpoints` and `write_dataset`)."""
    args = dict(
        policy_factory=str(Path(__file__).resolve()) + ":make_policy",
        env="gymnasium:CartPole-v1",
        dataset=inputs / "data",
        budget=6,
        out_dir=out,
        gamma=0.9,
        num_states=50,
        progress=False,
        fqe_kwargs=FAST_FQE,
        max_steps=25,
    )
    return {**args, **overrides}


def cartpole_cli(inputs: Path, out: Path, budget: int = 5, env: str = "gymnasium:CartPole-v1",
                 extra=(), fqe=("num_steps=150", "min_steps=50"),
                 data: str = "data") -> list[str]:  # fmt: skip
    """`torchrl-aops select` arguments of the same tiny CartPole run (`cartpole_run`); `fqe`:
    its `--fqe-option` values, `data` the dataset's folder in `inputs`."""
    return [
        "select",
        str(inputs / "ckpt"),
        "--policy-factory",
        str(Path(__file__).resolve()) + ":make_policy",
        "--env",
        env,
        "--dataset",
        str(inputs / data),
        "--budget",
        str(budget),
        "--out",
        str(out),
        "--gamma",
        "0.9",
        "--num-states",
        "50",
        "--max-steps",
        "25",
        "--no-progress",
        *(arg for option in fqe for arg in ("--fqe-option", option)),
        *extra,
    ]


TINY_FQE = ("num_steps=100", "hidden_sizes=[16]", "num_bootstrap=2", "min_steps=50")


def dir_bytes(out: Path, *, locks: bool = True) -> dict[str, str]:
    """SHA-256 of every file below `out` (a run directory), by relative path; `locks=False`
    leaves out the lock files (their bytes are a holder's PID, not the run)."""
    import hashlib

    return {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file() and (locks or not p.name.endswith(".lock"))
    }


def fresh_python(code: str, timeout: float = 300) -> str:
    """Run `code` in a fresh interpreter (this one's, nothing imported yet); its stdout,
    stripped, after asserting that it exited 0 (its stderr's tail says why not)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=timeout)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip()


def invoke_cli(*args: str):
    """`torchrl-aops ARGS` in this process (typer's runner); `.returncode` as a process has."""
    from typer.testing import CliRunner

    from torchrl_aops.workflow.cli import app

    res = CliRunner().invoke(app, list(args))
    res.returncode = res.exit_code
    return res


def make_policy() -> nn.Module:
    """A small Q-value actor for CartPole-v1 (one-hot actions)."""
    from torchrl.data import OneHot
    from torchrl.modules import QValueActor

    net = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    return QValueActor(net, in_keys=["observation"], spec=OneHot(2))


def make_env():
    """CartPole-v1 with episode starts marked (`is_init`), as FQE needs in the data."""
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    return TransformedEnv(GymEnv("CartPole-v1"), InitTracker())


def write_checkpoints(directory: Path, num: int = 4, seed: int = 0) -> list[nn.Module]:
    """`num` TorchRL checkpoints of random policies via `CheckpointRotation`."""
    from torchrl.checkpoint import Checkpoint, CheckpointRotation

    torch.manual_seed(seed)
    rotation = CheckpointRotation(directory, keep_last=num + 5)
    policies = []
    for i in range(num):
        policy = make_policy()
        with torch.no_grad():  # make the candidates clearly different
            policy.module[0].module[-1].bias.add_(torch.tensor([i - num / 2.0, 0.0]))
        rotation.save(Checkpoint(policy=policy), step=(i + 1) * 100)
        policies.append(policy)
    return policies


def write_dataset(directory: Path, frames: int = 400, seed: int = 0):
    """A random-policy CartPole dataset dumped with `rb.dumps(directory)`; returns the buffer."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs.utils import RandomPolicy

    env = make_env()
    env.set_seed(seed)
    data = env.rollout(
        frames, RandomPolicy(env.action_spec), auto_reset=True, break_when_any_done=False
    )
    rb = ReplayBuffer(storage=LazyTensorStorage(frames))
    rb.extend(data.reshape(-1))
    rb.dumps(directory)
    env.close()
    return rb


def slow_env():
    """CartPole-v1 whose steps take 4 ms longer, so a run can be killed mid-way."""
    import time

    from torchrl.envs import GymEnv

    class _SlowCartPole(GymEnv):
        def _step(self, tensordict):
            time.sleep(0.004)
            return super()._step(tensordict)

    return _SlowCartPole("CartPole-v1")


def write_corrupt_checkpoint(directory: Path) -> None:
    """A checkpoint directory whose manifest is not JSON."""
    bad = directory / "checkpoint-000000099999"
    bad.mkdir(parents=True)
    (bad / "manifest.json").write_text("{not json")


def write_run_inputs(root: Path) -> Path:
    """`root/ckpt` (4 CartPole checkpoints and a corrupt one) and `root/data` (300 frames)."""
    write_checkpoints(root / "ckpt", num=4)
    write_corrupt_checkpoint(root / "ckpt")
    write_dataset(root / "data", frames=300)
    return root


def env_factory_raising_oserror():
    """An env factory whose simulator cannot start (a missing device or licence file)."""
    raise OSError(2, "No such file or directory", "/dev/simulator0")


def not_an_env():
    """A 'module:function' that returns something other than a TorchRL env."""
    return {"observation": 0}


def dataset_raising():
    """A `--dataset module:function` whose database is down."""
    raise RuntimeError("database connection refused")


def policy_factory_raising():
    """A `--policy-factory module:function` that fails inside the user's own code."""
    raise RuntimeError("no weights server at http://localhost:9")


def make_pendulum_policy() -> nn.Module:
    """A linear deterministic actor for Pendulum-v1 (continuous actions)."""
    from tensordict.nn import TensorDictModule

    return TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])


def make_pendulum_env():
    """Pendulum-v1 with episode starts marked (`is_init`), as FQE needs in the data."""
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv

    return TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())


def write_pendulum_run_inputs(root: Path, num: int = 3, wild: int = 1, frames: int = 400) -> None:
    """`root/ckpt`: `num` Pendulum checkpoints, candidate `wild` acting 1e4 times harder
    than any action in the data (FQE diverges on it); `root/data`: random-policy data."""
    from torchrl.checkpoint import Checkpoint, CheckpointRotation
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs.utils import RandomPolicy

    torch.manual_seed(0)
    rotation = CheckpointRotation(root / "ckpt", keep_last=num + 5)
    for i in range(num):
        policy = make_pendulum_policy()
        if i == wild:
            with torch.no_grad():
                policy.module.weight.mul_(1e4)
        rotation.save(Checkpoint(policy=policy), step=(i + 1) * 100)
    env = make_pendulum_env()
    env.set_seed(0)
    data = env.rollout(frames, RandomPolicy(env.action_spec), auto_reset=True,
                       break_when_any_done=False)  # fmt: skip
    rb = ReplayBuffer(storage=LazyTensorStorage(frames))
    rb.extend(data.reshape(-1))
    rb.dumps(root / "data")
    env.close()


def continuous_transitions(n: int = 200, seed: int = 0):
    """`n` random transitions of a 3-d observation, 1-d action task with episode starts
    (`is_init` every 20 steps): enough for a tiny FQE, no simulator needed."""
    import torch
    from tensordict import TensorDict

    torch.manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, 3),
            "action": torch.randn(n, 1).clamp(-1, 1),
            "is_init": (torch.arange(n) % 20 == 0).unsqueeze(-1),
            "next": {
                "observation": torch.randn(n, 3),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
