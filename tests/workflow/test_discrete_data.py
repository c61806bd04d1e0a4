"""Discrete data as it comes: integer `(N,)`, `(N, 1)` and one-hot actions, through the real CLI.

Gymnasium (and Minari) store integer actions; TorchRL's `GymEnv` and the candidates here use
one-hot ones. Before `conform_actions`, `fqe` on integer actions stopped with "Expected one-hot
dataset actions of shape (N, num_actions) ...; use action_space='categorical'" (a Python
argument), `select` with "Expected the dataset's actions to have the shape (2,)".
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from aops_helpers import write_checkpoints
from tensordict import TensorDict
from torchrl.data import Categorical, LazyTensorStorage, OneHot, ReplayBuffer

from torchrl_aops.workflow.datasets import conform_actions

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"  # one-hot Q-value actors
FQE_OPTS = [
    *("--fqe-option", "num_steps=120", "--fqe-option", "hidden_sizes=[16]"),
    *("--fqe-option", "num_bootstrap=2", "--fqe-option", "min_steps=40"),
]


def _integer_action_data(frames: int = 300, seed: int = 0) -> TensorDict:
    """CartPole-v1 episodes with integer actions `(N,)`, as gymnasium gives them."""
    from torchrl.envs import GymEnv, InitTracker, TransformedEnv
    from torchrl.envs.utils import RandomPolicy

    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), InitTracker())
    env.set_seed(seed)
    data = env.rollout(
        frames, RandomPolicy(env.action_spec), auto_reset=True, break_when_any_done=False
    )
    env.close()
    assert data["action"].shape == (frames,) and not data["action"].is_floating_point()
    return data


def _dump(td: TensorDict, directory: Path) -> Path:
    rb = ReplayBuffer(storage=LazyTensorStorage(td.shape[0]))
    rb.extend(td)
    rb.dumps(directory)
    return directory


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("discrete")
    write_checkpoints(root / "ckpt", num=3)
    data = _integer_action_data()
    _dump(data, root / "int")
    _dump(data.set("action", data["action"].unsqueeze(-1)), root / "int1")
    _dump(data.set("action", torch.nn.functional.one_hot(data["action"][:, 0], 2)), root / "onehot")
    return root


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env.pop("TORCHRL_AOPS_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "torchrl_aops.workflow.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _fqe(inputs: Path, data: str, out: Path) -> list[str]:
    res = _cli(
        "fqe", str(inputs / "ckpt"), "--policy-factory", FACTORY, "--dataset", str(inputs / data),
        "--out", str(out), "--gamma", "0.9", *FQE_OPTS,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return res.stdout.splitlines()


@pytest.mark.slow  # two FQE runs in fresh processes
def test_fqe_gives_the_same_values_on_integer_and_one_hot_actions(inputs, tmp_path):
    one_hot = _fqe(inputs, "onehot", tmp_path / "a")
    assert len(one_hot) == 3
    assert _fqe(inputs, "int", tmp_path / "b") == one_hot  # (N,): converted, not refused
    assert _fqe(inputs, "int1", tmp_path / "c") == one_hot  # (N, 1) likewise


def test_select_runs_on_integer_actions_end_to_end(inputs, tmp_path):
    out = tmp_path / "out"
    res = _cli(
        "select", str(inputs / "ckpt"), "--policy-factory", FACTORY, "--env",
        "gymnasium:CartPole-v1", "--dataset", str(inputs / "int1"), "--budget", "2", "--out",
        str(out), "--gamma", "0.9", "--num-states", "40", "--max-steps", "20", "--no-progress",
        *FQE_OPTS,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()).parent == inputs / "ckpt"
    assert json.loads((out / "report.json").read_text())["num_rollouts"] == 2


def test_out_of_range_actions_name_the_cli_flags(inputs, tmp_path):
    data = _integer_action_data(frames=50)
    data.set("action", data["action"] + 1)  # values 1, 2: CartPole has 2 actions
    _dump(data, tmp_path / "bad")
    res = _cli(
        "fqe", str(inputs / "ckpt"), "--policy-factory", FACTORY, "--dataset",
        str(tmp_path / "bad"), "--out", str(tmp_path / "o"), *FQE_OPTS,
    )  # fmt: skip
    assert res.returncode == 2
    assert "in [0, 2)" in res.stderr and "--dataset" in res.stderr and "--env" in res.stderr
    assert "action_space=" not in res.stderr


@pytest.mark.parametrize(
    ("action", "spec", "expected"),
    [
        (torch.tensor([1, 0, 2]), OneHot(3), [[0, 1, 0], [1, 0, 0], [0, 0, 1]]),
        (torch.tensor([[1], [0], [2]]), OneHot(3), [[0, 1, 0], [1, 0, 0], [0, 0, 1]]),
        (torch.tensor([[0.0, 1.0], [1.0, 0.0]]), Categorical(2), [1, 0]),
        (torch.tensor([1.0, 0.0]), Categorical(2, shape=(1,)), [[1], [0]]),
        (torch.tensor([[1], [0]]), Categorical(2), [1, 0]),
    ],
)
def test_conform_actions_by_hand(action, spec, expected):
    td = TensorDict({"action": action, "next": {"action": action.clone()}}, [action.shape[0]])
    out = conform_actions(td, action_spec=spec)
    assert out["action"].long().tolist() == expected
    assert out["action"].dtype == spec.dtype
    assert torch.equal(out["next", "action"], out["action"])
    assert td["action"] is action  # the input is not changed


def test_conform_actions_leaves_matching_and_continuous_data_alone():
    td = TensorDict({"action": torch.tensor([0, 1])}, [2])
    assert conform_actions(td, action_spec=Categorical(2)) is td
    cont = TensorDict({"action": torch.rand(2, 3)}, [2])
    assert conform_actions(cont, policies=[lambda t: t.set("action", torch.rand(2, 3))]) is cont


def test_conform_actions_refuses_continuous_data_for_a_discrete_env():
    td = TensorDict({"action": torch.rand(4, 2)}, [4])
    with pytest.raises(ValueError, match=r"to be discrete actions .* check --dataset and --env"):
        conform_actions(td, action_spec=OneHot(2))


def test_fqe_in_python_points_to_conform_actions_and_works_after_it():
    from aops_helpers import make_policy

    from torchrl_aops.offline.fqe import FQE

    torch.manual_seed(0)
    policies = [make_policy() for _ in range(2)]
    data = _integer_action_data(frames=120)
    fqe = FQE(policies, gamma=0.9, num_steps=20, min_steps=10, num_bootstrap=2, progress=False)
    with pytest.raises(ValueError, match=r"got shape \(120,\); convert the data with .*conform"):
        fqe.fit(data)
    result = fqe.fit(conform_actions(data, policies=policies))
    assert torch.isfinite(result.value).all()
