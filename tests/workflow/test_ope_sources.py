"""The registry of OPE sources: one entry per source, read by the settings, the store's
records, the run's offline step, the report and the hook."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

from torchrl_aops.workflow import _cache, _hook_estimates
from torchrl_aops.workflow.ope_sources import SOURCES, ope_record_keys, sources_of
from torchrl_aops.workflow.settings import OPE_SOURCES, RunSettings
from torchrl_aops.workflow.state._records import OPE_RECORD_KEYS, ope_sources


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
        assert callable(getattr(_hook_estimates.SnapshotEstimates, source.hook_method))
        assert len({source.value_key, source.stderr_key}) == 2


def test_importing_the_registry_imports_no_torch():
    code = "import sys, torchrl_aops.workflow.ope_sources; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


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
