"""`select --dataset mcap:... --record-mcap ...` end to end on a small real CartPole run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from aops_helpers import write_checkpoints
from torchrl_aops.integrations.mcap import McapRecorder, read_transitions
from typer.testing import CliRunner

from torchrl_aops.workflow.cli import app
from torchrl_aops.workflow.rollouts import RolloutRunner
from torchrl_aops.workflow.state.store import STATE_FILE, has_run_state, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[3]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Checkpoints, and a random-policy CartPole dataset recorded as MCAP with its spec."""
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import RandomPolicy

    root = tmp_path_factory.mktemp("mcap_cli")
    write_checkpoints(root / "ckpt", num=3)
    torch.manual_seed(0)
    policy = RandomPolicy(GymEnv("CartPole-v1").action_spec)
    with McapRecorder(root / "logs" / "random.mcap") as rec:
        rec.add_candidate(policy, name="random")
        with RolloutRunner(lambda: GymEnv("CartPole-v1"), recorder=rec) as runner:
            for seed in range(12):
                runner.run(policy, seed=seed)
    spec = McapRecorder.spec_of("random", action_dtype="int64")
    (root / "spec.toml").write_text(spec.to_toml())
    return root


def _messages(path: Path, topic: str) -> list[dict]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


@pytest.mark.slow
def test_select_from_mcap_and_record_mcap(inputs, tmp_path):
    out, rec = tmp_path / "out", tmp_path / "rec.mcap"
    args = [
        "select",
        str(inputs / "ckpt"),
        *("--policy-factory", FACTORY),
        *("--env", "gymnasium:CartPole-v1"),
        *("--dataset", f"mcap:{inputs / 'logs' / '*.mcap'}"),
        *("--mcap-spec", str(inputs / "spec.toml")),
        *("--record-mcap", str(rec)),
        *("--budget", "4"),
        *("--out", str(out)),
        *("--gamma", "0.9"),
        *("--num-states", "50"),
        *("--max-steps", "25"),
        "--no-progress",
        *("--fqe-option", "num_steps=100"),
        *("--fqe-option", "hidden_sizes=[16]"),
        *("--fqe-option", "num_bootstrap=2"),
        *("--fqe-option", "min_steps=50"),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    state = read_state(out / STATE_FILE)
    fqe = json.loads((out / "fqe.json").read_text())
    assert len(fqe["values"]) == 3
    observations = state["observations"]
    assert len(observations) == 4

    # the recording: one episode per rollout, with the reported returns, in order
    assert rec.is_file() and not rec.with_name("rec.mcap.partial").exists()
    episodes = _messages(rec, "/aops/episodes")
    assert [(e["candidate"], e["seed"], e["discounted_return"]) for e in episodes] == [
        (o["candidate"], o["seed"], o["value"]) for o in observations
    ]
    assert all(Path(e["checkpoint"]).is_dir() for e in episodes)
    posterior = _messages(rec, "/aops/posterior")
    assert [p["num_observations"] for p in posterior] == [1, 2, 3, 4]
    assert {c["name"] for c in posterior[-1]["candidates"]} == {
        r["id"] for r in state["candidates"]
    }
    assert sum(c["p_best"] for c in posterior[-1]["candidates"]) == pytest.approx(1.0, abs=0.02)
    report = json.loads((out / "report.json").read_text())
    rec_id = report["recommendation"]["name"]
    last = {c["name"]: c for c in posterior[-1]["candidates"]}[rec_id]
    assert last["mean"] == pytest.approx(report["recommendation"]["posterior_mean"])
    from mcap.reader import make_reader

    with rec.open("rb") as f:
        names = [a.name for a in make_reader(f).iter_attachments()]
    assert names == ["report.png"]
    # each candidate's episodes read back as transitions
    for cand in {o["candidate"] for o in observations}:
        td = read_transitions(rec, McapRecorder.spec_of(cand, action_dtype="int64"))
        runs = [o for o in observations if o["candidate"] == cand]
        assert int(td["episode"].max()) + 1 == len(runs)
        assert int(td["is_init"].sum()) == len(runs)

    # rerun on the same logs under another path: the FQE cache (content + spec) is reused
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "x.mcap").write_bytes((inputs / "logs" / "random.mcap").read_bytes())
    res = CliRunner().invoke(
        app,
        [
            "fqe",
            str(inputs / "ckpt"),
            *("--policy-factory", FACTORY),
            *("--dataset", f"mcap:{moved}"),
            *("--mcap-spec", str(inputs / "spec.toml")),
            *("--out", str(out)),
            *("--gamma", "0.9"),
            *args[args.index("--fqe-option") :],
        ],
    )
    assert res.exit_code == 0, res.output
    assert json.loads((out / "fqe.json").read_text()) == fqe


def test_mcap_dataset_without_spec_is_one_clear_line(inputs, tmp_path):
    res = CliRunner().invoke(
        app,
        [
            "fqe",
            str(inputs / "ckpt"),
            *("--policy-factory", FACTORY),
            *("--dataset", f"mcap:{inputs / 'logs'}"),
            *("--out", str(tmp_path / "o")),
        ],
    )
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        f"Error: Expected an MCAP spec for dataset 'mcap:{inputs / 'logs'}'; pass --mcap-spec "
        "FILE (a TOML file, see docs/mcap.md) or dataset_options={'spec': ...}."
    ]


def test_bad_mcap_log_leaves_no_state(inputs, tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text((inputs / "spec.toml").read_text().replace('"action"]', '"torque"]'))
    out = tmp_path / "out"
    args = [
        "select",
        str(inputs / "ckpt"),
        *("--policy-factory", FACTORY),
        *("--env", "gymnasium:CartPole-v1"),
        *("--dataset", f"mcap:{inputs / 'logs'}"),
        *("--mcap-spec", str(spec)),
        *("--budget", "2"),
        *("--out", str(out)),
        *("--record-mcap", str(tmp_path / "rec.mcap")),
        "--no-progress",
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert list(tmp_path.glob("rec.mcap*")) == []
    (line,) = res.stderr.strip().splitlines()
    assert "random.mcap" in line and "'torque'" in line and "log_time" in line
    assert not has_run_state(out)


def test_torchrl_load_dataset_mcap_gives_the_transitions_of_dataset_mcap(inputs):
    from torchrl.data import TensorDictReplayBuffer
    from torchrl.data.datasets import load_dataset, utils
    from torchrl_aops.integrations.mcap import register, torchrl_dataset

    from torchrl_aops.workflow.datasets import resolve_dataset

    location = str(inputs / "logs" / "*.mcap")
    spec = str(inputs / "spec.toml")
    assert "mcap" not in utils._DATASET_REGISTRY or (
        utils._DATASET_REGISTRY["mcap"] is torchrl_dataset
    )  # importing the package registered nothing
    register()
    register()  # idempotent
    rb = load_dataset(f"mcap:{location}", spec=spec, batch_size=8)
    assert isinstance(rb, TensorDictReplayBuffer) and rb.sample().shape == (8,)
    ours = resolve_dataset(f"mcap:{location}", options={"spec": spec}).load()[:]
    theirs = rb[:].exclude("index")  # the buffer adds where each row is stored
    assert theirs.shape == ours.shape and ours.shape[0] > 100
    flat_ours, flat_theirs = ours.flatten_keys("."), theirs.flatten_keys(".")
    assert set(flat_ours.keys()) == set(flat_theirs.keys())
    for key in flat_ours.keys():
        assert torch.equal(flat_ours[key], flat_theirs[key]), key


def test_register_refuses_to_replace_another_mcap_factory():
    from torchrl.data.datasets import register_dataset, utils
    from torchrl_aops.integrations.mcap import register, torchrl_dataset

    saved = utils._DATASET_REGISTRY.get("mcap")
    try:
        register_dataset("mcap", "other.pkg:Reader", replace=True)
        with pytest.raises(ValueError, match="pass replace=True"):
            register()
        assert utils._DATASET_REGISTRY["mcap"] == "other.pkg:Reader"  # unchanged
        register(replace=True)
        assert utils._DATASET_REGISTRY["mcap"] is torchrl_dataset
    finally:
        if saved is None:
            utils._DATASET_REGISTRY.pop("mcap", None)
        else:
            utils._DATASET_REGISTRY["mcap"] = saved
