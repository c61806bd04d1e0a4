"""The registry of OPE sources: one entry per source, read by the settings, the store's
records, the run's offline step, the report and the hook."""

from __future__ import annotations

import inspect
import json
import re
from pathlib import Path

import pytest
import torch
from aops_helpers import (
    cartpole_cli,
    cartpole_run,
    fresh_python,
    invoke_cli,
    make_policy,
    write_dataset,
    write_run_inputs,
)

from torchrl_aops.errors import SettingError
from torchrl_aops.workflow import _cache, _hook_estimates
from torchrl_aops.workflow.ope_sources import SOURCES, cache_files, ope_record_keys, sources_of
from torchrl_aops.workflow.run.front import select_checkpoints
from torchrl_aops.workflow.run.remote import CACHE_FILES
from torchrl_aops.workflow.rundir import FQE_FILE, MODEL_ENSEMBLE_FILE, MODEL_FILE
from torchrl_aops.workflow.settings import OPE_SOURCES, RunSettings
from torchrl_aops.workflow.state._records import OPE_RECORD_KEYS, ope_sources
from torchrl_aops.workflow.state.store import read_state


def test_every_reader_takes_the_registry_order_and_names():
    assert OPE_SOURCES == ("fqe", "model") == tuple(SOURCES)
    assert OPE_RECORD_KEYS == ope_record_keys() == (("ope", "ope_stderr"),
                                                    ("ope_model", "ope_model_stderr"))  # fmt: skip
    # The selector's order whatever the order `ope` names them in.
    assert [s.name for s in sources_of(("model", "fqe"))] == ["fqe", "model"]
    records = [{"id": "a", "ope_model": 1.0}, {"id": "b", "ope": None}]
    assert ope_sources(records) == [("ope_model", "ope_model_stderr")]


def test_each_entry_names_what_exists():
    fields = set(inspect.signature(RunSettings).parameters)
    for source in SOURCES.values():
        estimate = source.estimator()
        assert getattr(_cache, estimate.__name__) is estimate
        params = inspect.signature(estimate).parameters
        assert {source.settings_kwarg, "cached_only", "data_id", "gamma", "seed"} <= set(params)
        assert source.settings in fields
        hook = source.hook_estimate()
        assert hook is getattr(_hook_estimates.SnapshotEstimates, hook.__name__)
        assert len({source.value_key, source.stderr_key}) == 2
    assert cache_files() == CACHE_FILES == (FQE_FILE, MODEL_FILE, MODEL_ENSEMBLE_FILE)


@pytest.fixture()
def toy_source(monkeypatch):
    """The toy source of `tests/toy_ope_source.py`, registered: its one entry."""
    import toy_ope_source

    monkeypatch.setitem(SOURCES, "toy", toy_ope_source.ENTRY)
    return toy_ope_source


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def test_a_new_source_is_one_file_and_one_entry(toy_source, inputs, tmp_path):
    """Registered, a source reaches the settings, the run (its cached estimate joins the
    selector as a second OPE row), the store, the report, a resume, the CLI and the hook."""
    out = tmp_path / "out"
    run = cartpole_run(inputs, out, ope=("fqe", "toy"), ope_options={"toy": {"scale": 2.0}})
    result = select_checkpoints(inputs / "ckpt", **run)
    assert result.selector.observations.ope.shape[0] == 2  # fqe and toy, the registry's order
    report = json.loads((out / "report.json").read_text())
    toy = [c["estimates"]["toy"] for c in report["candidates"]]
    assert all(t["value"] is not None and t["stderr"] == 0.5 for t in toy)
    assert [t["action_mean"] * 2.0 for t in toy] == pytest.approx([t["value"] for t in toy])
    assert json.loads((out / toy_source.CACHE).read_text())  # its cache, in the run's directory
    state = read_state(out / "state.db")
    assert state["config"]["ope_options"] == {"toy": {"scale": 2.0}}
    assert all(c.get("ope_toy") is not None for c in state["candidates"])
    # Resumed with other settings of the source: refused, naming them.
    with pytest.raises(ValueError, match="ope_options"):
        select_checkpoints(inputs / "ckpt", **{**run, "resume": True,
                                               "ope_options": {"toy": {"scale": 3.0}}})  # fmt: skip
    # Its settings are checked at the door.
    with pytest.raises(SettingError, match="ope_options") as info:
        RunSettings(env="e", ope=("fqe",), ope_options={"toy": {"scale": 2.0}})
    assert "include 'toy'" in str(info.value)
    with pytest.raises(SettingError, match="its settings are `fqe`"):
        RunSettings(env="e", ope=("fqe",), ope_options={"fqe": {}})


def test_a_new_source_from_the_command_line_and_the_hook(toy_source, inputs, tmp_path):
    from torchrl_aops.workflow.hook import ActivePolicySelectorHook

    out = tmp_path / "cli"
    args = cartpole_cli(inputs, out, budget=2, extra=["--ope", "fqe,toy", "--ope-option",
                                                      "toy.scale=3"])  # fmt: skip
    res = invoke_cli(*args)
    assert res.exit_code == 0, res.output
    assert read_state(out / "state.db")["config"]["ope_options"] == {"toy": {"scale": 3}}
    bad = invoke_cli(*cartpole_cli(inputs, tmp_path / "bad", extra=["--ope-option", "scale=3"]))
    assert bad.exit_code == 2 and "NAME.KEY=VALUE" in " ".join(bad.output.split())
    rb = write_dataset(tmp_path / "hook_data", frames=300)
    hook = ActivePolicySelectorHook(
        {}, "gymnasium:CartPole-v1", rb, every=1, episodes_per_round=1, max_steps=10,
        num_states=20, ope=("toy",), ope_options={"toy": {"scale": 2.0}},
    )  # fmt: skip
    policy = make_policy()
    hook.step(policy, frames=1)
    hook.step(make_policy(), frames=2)
    assert hook.recommendation() is not None  # the second snapshot's estimate joined
    ope = hook.selector.observations.ope[0]
    assert bool(torch.isfinite(ope).all())
    expected = toy_source.hook_estimate(hook, policy)[0]
    assert float(ope[0]) == pytest.approx(expected)
    hook.close()


def test_importing_the_registry_imports_no_torch():
    code = "import sys, torchrl_aops.workflow.ope_sources; print('torch' in sys.modules)"
    assert fresh_python(code) == "False"


# The rule that keeps the registry the one place a source is: no module of the workflow wing
# branches on a source's name (`if "fqe" in s.ope`, `source == "model"`) but the registry and
# the settings (whose `fqe` and `model` fields hold the sources' settings).
ROOT = Path(__file__).resolve().parents[2]
_NAMES = "|".join(re.escape(n) for n in SOURCES)
_BRANCH = re.compile(rf"""(==|!=)\s*["']({_NAMES})["']|["']({_NAMES})["']\s+(not\s+)?in\b""")
_ALLOWED = {"ope_sources.py", "settings.py"}


def branches_on_a_source(wing: Path) -> list[str]:
    """`path:line` of each branch on a source's name in the modules under `wing`."""
    found = []
    for path in sorted(wing.rglob("*.py")):
        if path.name in _ALLOWED:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if _BRANCH.search(line.split("#", 1)[0]):
                found.append(f"{path.relative_to(wing)}:{n}")
    return found


def test_no_module_branches_on_a_source_name():
    assert branches_on_a_source(ROOT / "torchrl_aops" / "workflow") == []


def test_the_rule_finds_a_planted_branch(tmp_path):
    (tmp_path / "run").mkdir()
    planted = 'if "model" in s.ope:\n    pass\nok = "fqe"  # a name\nif kind == "fqe": x = 1\n'
    (tmp_path / "run" / "_offline.py").write_text(planted)
    (tmp_path / "settings.py").write_text('if "model" not in ope:\n    pass\n')  # allowed there
    assert branches_on_a_source(tmp_path) == ["run/_offline.py:1", "run/_offline.py:4"]
