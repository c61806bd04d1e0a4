"""`--dataset PREFIX:ID` through TorchRL's dataset registry, on a real Minari dataset made here.

The Minari dataset is recorded with Minari's own `DataCollector` on gymnasium's CartPole-v1
(integer actions), into a local Minari store (`MINARI_DATASETS_PATH`): no download.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from aops_helpers import write_checkpoints

from torchrl_aops.workflow.datasets import (
    DatasetSource,
    resolve_dataset,
    torchrl_dataset_prefixes,
)

minari = pytest.importorskip("minari")  # the `test` extra installs it
torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"
DATASET = "cartpole/random-v0"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A local Minari store holding 400 random CartPole-v1 steps, made by `DataCollector`."""
    import gymnasium as gym

    path = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    env = minari.DataCollector(gym.make("CartPole-v1"))
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(400):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    with pytest.warns(UserWarning):  # Minari asks for an author, a description, ...
        env.create_dataset(dataset_id=DATASET, algorithm_name="random")
    env.close()
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


def test_torchrl_prefixes_are_known():
    assert {"minari", "d4rl", "openx", "atari_dqn", "lerobot"} <= set(torchrl_dataset_prefixes())


def test_minari_dataset_is_read_as_transitions_and_keyed_by_content(store):
    src = resolve_dataset(f"minari:{DATASET}")
    assert isinstance(src, DatasetSource) and src.cache_key.startswith("sha256:")
    td = src.load()
    episodes = list(minari.load_dataset(DATASET).iterate_episodes())
    assert td.shape[0] == sum(len(e.actions) for e in episodes) == 400
    first, last = episodes[0], episodes[-1]
    n0 = len(first.actions)
    np.testing.assert_array_equal(td["observation"][:n0].numpy(), first.observations[:-1])
    np.testing.assert_array_equal(td["next", "observation"][:n0].numpy(), first.observations[1:])
    np.testing.assert_array_equal(td["action"][-len(last.actions) :].numpy(), last.actions)
    assert td["next", "reward"].sum().item() == sum(e.rewards.sum() for e in episodes)
    assert int(td["is_init"].sum()) == len(episodes) and bool(td["is_init"][0])
    assert int(td["next", "done"].sum()) == sum(
        int(e.terminations[-1] or e.truncations[-1]) for e in episodes
    )
    assert resolve_dataset(f"minari:{DATASET}").cache_key == src.cache_key


def test_torchrl_015_minari_converter_loses_the_content(store, tmp_path):
    # Why `minari:` from the local store is read through Minari's API: TorchRL 0.15.0's
    # converter writes its copy with `memmap_like` (shapes, no content). If this fails,
    # TorchRL fixed it: `minari:` can go through `load_dataset(..., load_from_local_minari=True)`.
    from torchrl.data.datasets import load_dataset

    rb = load_dataset(
        f"minari:{DATASET}", batch_size=1, root=tmp_path, download=False,
        load_from_local_minari=True,
    )  # fmt: skip
    td = rb[:]
    assert td.shape[0] == 400
    assert not td["next", "reward"].any() and not td["observation"].any()


def test_missing_dataset_is_local_only_and_names_the_download_flag(store, tmp_path):
    with pytest.raises(ValueError, match=r"local data only; --dataset-download fetches it"):
        resolve_dataset("d4rl:halfcheetah-medium-v2", options={"root": str(tmp_path)})
    with pytest.raises(ValueError, match=r"always download; pass --dataset-download"):
        resolve_dataset("openml:adult_onehot")
    with pytest.raises(ValueError, match=r"no dataset options for 'minari:cartpole"):
        resolve_dataset(f"minari:{DATASET}", options={"root": str(tmp_path)})


def test_select_on_a_minari_dataset_end_to_end(store, tmp_path):
    write_checkpoints(tmp_path / "ckpt", num=3)
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MINARI_DATASETS_PATH": str(store)}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "torchrl_aops.workflow.cli",
            "select",
            str(tmp_path / "ckpt"),
            "--policy-factory",
            FACTORY,
            "--env",
            "gymnasium:CartPole-v1",
            "--dataset",
            f"minari:{DATASET}",
            "--budget",
            "2",
            "--out",
            str(out),
            "--gamma",
            "0.9",
            "--num-states",
            "40",
            "--max-steps",
            "20",
            "--no-progress",
            "--fqe-option",
            "num_steps=100",
            "--fqe-option",
            "min_steps=30",
            "--fqe-option",
            "num_bootstrap=2",
            "--fqe-option",
            "hidden_sizes=[16]",
        ],  # fmt: skip
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()).parent == tmp_path / "ckpt"
    report = json.loads((out / "report.json").read_text())
    assert report["num_rollouts"] == 2
    fqe = json.loads((out / "fqe.json").read_text())["values"]
    values = [v["value"] for v in fqe.values()]
    assert all(np.isfinite(values)) and max(values) > 0.5  # rewards of 1 per step, not zeros


def test_cli_names_the_download_flag(tmp_path):
    from typer.testing import CliRunner

    from torchrl_aops.workflow.cli import app

    write_checkpoints(tmp_path / "ckpt", num=1)
    args = ["fqe", str(tmp_path / "ckpt"), "--policy-factory", FACTORY, "--out"]
    args += [str(tmp_path / "o"), "--dataset", "d4rl:hopper-medium-v2", "--dataset-option"]
    res = CliRunner().invoke(app, [*args, f"root={tmp_path / 'none'}"])
    assert res.exit_code == 2 and "--dataset-download fetches it" in res.output
    bad = CliRunner().invoke(app, [*args, "root"])
    assert bad.exit_code == 2 and "expected KEY=VALUE (e.g. root=/data/minari)" in bad.output
