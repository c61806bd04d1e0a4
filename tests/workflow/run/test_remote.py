"""What a remote place for a run's background estimates is given (`workflow/run/remote.py`):
the payload estimated into a run directory of its own, the cache files it sends back."""

from __future__ import annotations

import json
import pickle

import torch
from aops_helpers import continuous_transitions
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_aops.workflow.run.remote import CACHE_FILES, estimate_payload
from torchrl_aops.workflow.rundir import RunDir

torch.set_num_threads(1)
FQE = {"num_steps": 60, "hidden_sizes": (8,), "num_bootstrap": 2, "min_steps": 20,
       "lstd_every": 20, "batch_size": 64}  # fmt: skip


def _payload(run_dir: str) -> bytes:
    data = continuous_transitions()
    policies = [
        TensorDictModule(nn.Sequential(nn.Linear(3, 1), nn.Tanh()), ["observation"], ["action"])
        for _ in range(2)
    ]
    needed = {"gamma": 0.9, "seed": 0, "ope": ("fqe",), "fqe": FQE, "model": {}}
    return pickle.dumps((["a", "b"], policies, data, run_dir, needed, "tag"))


def test_the_payload_is_estimated_into_the_directory_given(tmp_path):
    home, scratch = tmp_path / "run", tmp_path / "scratch"
    home.mkdir()
    scratch.mkdir()
    estimate_payload(_payload(str(home)), str(scratch), progress=True)
    assert not any(home.iterdir())  # the run's own directory is not written
    values = json.loads((scratch / "fqe.json").read_text())["values"]
    assert sorted(values) == ["a", "b"] and all("value" in v for v in values.values())
    assert (scratch / "ope_progress.json").is_file()  # how far it got, for `status`
    estimate_payload(_payload(str(home)))  # by default: the run's own directory
    assert (home / "fqe.json").read_bytes() == (scratch / "fqe.json").read_bytes()


def test_the_cache_files_are_the_run_directorys():
    run_dir = RunDir("x")
    assert CACHE_FILES == tuple(
        p.name for p in (run_dir.fqe_file, run_dir.model_file, run_dir.model_ensemble_file)
    )
