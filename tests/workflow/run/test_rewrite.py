"""`rewrite_report`: the report written again from a run's saved state, by its recorded rule."""

from __future__ import annotations

import json

import torch

from torchrl_aops.selection.posterior import deploy_decision
from torchrl_aops.workflow.run.rewrite import rewrite_report
from torchrl_aops.workflow.state.store import SelectionStore


def _prepared(out):
    """A run's state: three candidates with OPE, their distances, two returns."""
    with SelectionStore(out / "state.db", config={"seed": 0}) as store:
        store.add_candidates([{"id": c, "ope": float(i)} for i, c in enumerate("abc")])
        store.set_distances(torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]]))
        store.record("b", 1.5, seed=0)
        store.record("c", 2.5, seed=1)


def test_rewrite_report_decides_again_by_the_rule_the_run_recorded(tmp_path):
    _prepared(tmp_path)
    run, data = rewrite_report(tmp_path)  # no report yet: the paper's rule
    assert json.loads((tmp_path / "report.json").read_text()) == data
    assert data["recommendation"]["index"] == run.selector.recommend()
    assert data["num_rollouts"] == 2 and data["metadata"]["retractions"] == 0
    rule = {"rule": "lcb", "must_beat": None, "confidence": 0.9}
    data["metadata"]["deploy"] = rule
    (tmp_path / "report.json").write_text(json.dumps(data))
    run, again = rewrite_report(tmp_path)
    want = deploy_decision(run.selector, rule="lcb", confidence=0.9, seed=0)
    assert again["recommendation"]["index"] == want["candidate"]
    assert again["metadata"]["deploy"]["rule"] == "lcb"


def test_previous_report_that_is_not_json_is_ignored_with_a_line(tmp_path, capsys):
    from torchrl_aops.workflow.run.rewrite import _previous_report

    assert _previous_report(tmp_path / "report.json") == {}  # none yet
    bad = tmp_path / "report.json"
    bad.write_bytes(b"\xff{not json")
    assert _previous_report(bad) == {}
    assert "is not valid JSON" in capsys.readouterr().err
    bad.write_text("[1, 2]")
    assert _previous_report(bad) == {}
    bad.write_text('{"metadata": {"deploy": {"rule": "lcb"}}}')
    assert _previous_report(bad)["metadata"]["deploy"]["rule"] == "lcb"
