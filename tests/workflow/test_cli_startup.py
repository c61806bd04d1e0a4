"""What each command imports: `--help`, `--version` and the verbs that only touch the log import
no torch; `suggest` and `status` only the selector's (torch, GPyTorch), never torchrl.

Behaviour, not timing: each command runs in a fresh process and reports `sys.modules` at its
end. The times are measured by `benchmarks/cli_startup.py` (docs/benchmarks.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from torchrl_aops.workflow import operator
from torchrl_aops.workflow.state.store import SelectionStore, read_state

# Heavy packages, by their top-level name.
TORCH_STACK = ("torch", "torchrl", "tensordict", "gpytorch", "linear_operator", "scipy", "sympy")
TORCHRL = ("torchrl", "tensordict")

_RUN = textwrap.dedent(
    """
    import json, sys
    from torchrl_aops.workflow.cli import app

    codes = []
    for args in json.loads(sys.argv[1]):
        try:
            app(args)
        except SystemExit as exit:
            codes.append(exit.code)
    loaded = sorted({name.split(".")[0] for name in sys.modules})
    print(json.dumps({"codes": codes, "loaded": loaded}))
    """
)


def _run(*commands: list[str]) -> tuple[list, set[str]]:
    """Run CLI commands in one fresh process: their exit codes and the packages loaded."""
    out = subprocess.run(
        [sys.executable, "-c", _RUN, json.dumps(list(commands))],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result["codes"], set(result["loaded"])


@pytest.fixture
def run_dir(tmp_path):
    """A prepared run (three candidates, OPE, distances) with two reserved slots."""
    with SelectionStore(tmp_path / "state.db", config={"seed": 0}) as store:
        store.add_candidates([{"id": c, "ope": float(i)} for i, c in enumerate("abc")])
        store.set_distances(torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]]))
    return tmp_path, operator.suggest(tmp_path, 2)


def test_importing_the_cli_imports_no_torch():
    code = (
        "import json, sys, torchrl_aops.workflow.cli\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    loaded = set(json.loads(out.stdout))
    assert loaded.isdisjoint(TORCH_STACK), sorted(loaded & set(TORCH_STACK))


def test_help_and_version_import_no_torch():
    codes, loaded = _run(["--version"], ["--help"], ["observe", "--help"])
    assert codes == [0, 0, 0]
    assert loaded.isdisjoint(TORCH_STACK), sorted(loaded & set(TORCH_STACK))


def test_observe_retract_and_release_import_no_torch(run_dir):
    out, (first, second) = run_dir
    codes, loaded = _run(
        ["observe", str(out), first.candidate, "-3.5", "--seed", str(first.seed)],
        ["retract", str(out), first.observation_id, "--reason", "a wrong reading"],
        ["release", str(out), str(second.seed)],
    )
    assert codes == [0, 0, 0]
    assert loaded.isdisjoint(TORCH_STACK), sorted(loaded & set(TORCH_STACK))
    # They did their work: the return is recorded and withdrawn, the other slot is free.
    state = read_state(out / "state.db")
    assert [r["id"] for r in state["retractions"]] == [first.observation_id]
    assert state["observations"] == []
    assert operator.status(out).pending == ()


def test_suggest_and_status_import_the_selector_but_not_torchrl(run_dir):
    out, _ = run_dir
    codes, loaded = _run(["status", str(out)], ["suggest", str(out), "--json"])
    assert codes == [0, 0]
    assert {"torch", "gpytorch"} <= loaded  # the GP posterior is what they read
    assert loaded.isdisjoint(TORCHRL), sorted(loaded & set(TORCHRL))
