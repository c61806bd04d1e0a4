"""The same command gives the same numbers: zoo build and FQE in fresh processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_SCRIPT = """
import json, sys
import torch
from torchrl_aops.integrations.zoo import snapshots as zoo_mod
from torchrl_aops.offline.fqe import FQE
from torchrl_aops.offline.weights import policy_weights_hash
from torchrl_aops.workflow.datasets import dataset_id

out, name, build = sys.argv[1], sys.argv[2], sys.argv[3] == "build"
zoo = (zoo_mod.build_zoo(name, out, seed=0, fast=True) if build else zoo_mod.load_zoo(name, out))
res = FQE(zoo.policies, gamma=zoo.gamma, seed=0, num_steps=200, hidden_sizes=(32,),
          num_bootstrap=2, min_steps=50).fit(zoo.dataset)
print(json.dumps({
    "weights": [policy_weights_hash(p.state_dict()) for p in zoo.policies],
    "data": dataset_id(zoo.dataset),
    "true_values": zoo.true_values.tolist(),
    "fqe": res.value.tolist(),
    "fqe_stderr": res.stderr.tolist(),
}))
"""


def _run(args, threads):
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "OPENBLAS_NUM_THREADS": "1",
        "PYTHONHASHSEED": "random",
    }
    res = subprocess.run(
        [sys.executable, "-c", _SCRIPT, *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_fast_zoo_and_fqe_are_identical_in_fresh_processes(tmp_path):
    name = "cartpole_swingup"
    a = _run([str(tmp_path / "a"), name, "build"], threads=1)
    b = _run([str(tmp_path / "b"), name, "build"], threads=1)
    assert a["weights"] == b["weights"]  # the zoo build
    assert a["data"] == b["data"]
    assert a["true_values"] == b["true_values"]
    assert a["fqe"] == b["fqe"] and a["fqe_stderr"] == b["fqe_stderr"]  # bit for bit
    again = _run([str(tmp_path / "a"), name, "load"], threads=1)  # FQE alone, a third process
    assert again["fqe"] == a["fqe"] and again["data"] == a["data"]
