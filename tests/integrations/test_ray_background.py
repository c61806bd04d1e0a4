"""A `select --backend ray` run's background estimates as a Ray task, on a real local cluster."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from aops_helpers import cartpole_run, write_run_inputs

from torchrl_aops.workflow.run.front import select_checkpoints
from torchrl_aops.workflow.state.store import read_state

ray = pytest.importorskip("ray", reason="the `ray` extra is not installed")
pytestmark = pytest.mark.serial  # a Ray cluster of its own

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def _report(out):
    return json.loads((out / "report.json").read_text())


def test_the_estimates_train_as_a_ray_task_and_join_the_run(cluster, inputs, tmp_path, monkeypatch):
    from torchrl_aops.workflow.run import _background

    relayed = []

    class Recording(_background.ProgressFile):  # what reaches the run's progress file
        def __call__(self, state):
            relayed.append(dict(state))
            super().__call__(state)

    monkeypatch.setattr(_background, "ProgressFile", Recording)
    monkeypatch.setattr("torchrl_aops.integrations.ray.background.RELAY_EVERY", 0.05)
    local = tmp_path / "local"
    select_checkpoints(inputs / "ckpt", **cartpole_run(inputs, local, ope_wait=0.5))
    out = tmp_path / "ray"
    result = select_checkpoints(
        inputs / "ckpt", **cartpole_run(inputs, out, ope_wait=0.5, backend="ray", workers=2)
    )
    arrival = _report(out)["metadata"]["ope_arrival"]
    assert arrival["where"] == "ray" and arrival["returns_before"] >= 2
    # The task's caches were written into the run directory: the same estimates as a local
    # child's, and a rerun reads them from there.
    ray_ope = [c["ope"] for c in _report(out)["candidates"]]
    assert ray_ope == pytest.approx([c["ope"] for c in _report(local)["candidates"]], rel=1e-4)
    assert json.loads((out / "fqe.json").read_text())["values"]
    assert result.num_rollouts == 6 and len(read_state(out / "state.db")["observations"]) == 6
    # The task's progress came back through its relay while it trained (the local child's
    # run writes its own file, not through this sink).
    assert any("FQE" in s["description"] for s in relayed), relayed
    assert {"description", "completed", "total", "started"} <= set(relayed[-1])
    assert not (out / "ope_progress.json").exists()  # gone with the task


def test_a_failing_task_is_followed_by_the_foreground(cluster, inputs, tmp_path, monkeypatch):
    from torchrl_aops.integrations.ray import background

    def broken(payload, caches, relay=None):
        raise RuntimeError("the worker cannot import the policies' classes")

    monkeypatch.setattr(background, "estimate_in_scratch", broken)
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    with pytest.warns(RuntimeWarning, match="failed in their background ray.*cannot import"):
        select_checkpoints(
            inputs / "ckpt", **cartpole_run(inputs, out, ope_wait=0.5, backend="ray")
        )
    assert _report(out)["metadata"]["ope_arrival"]["where"] == "foreground"
    assert all(c["ope"] is not None for c in _report(out)["candidates"])
