"""report.json content and report.png, checked against the selector's own state by hand."""

from __future__ import annotations

import json

import pytest
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.workflow.report import report_data, write_report

torch.set_num_threads(1)


def _selector():
    d = torch.tensor([[0.0, 0.3, 1.0], [0.3, 0.0, 1.0], [1.0, 1.0, 0.0]])
    sel = ActivePolicySelector(
        d, ope=[1.0, 2.0, float("nan")], ope_stderr=[0.1, 0.2, 0.0], names=["a", "b", "c"], seed=0
    )
    for k, v in [(1, 2.5), (1, 2.7), (2, 0.5)]:
        sel.observe(k, v)
    return sel


def test_report_json_and_png(tmp_path):
    sel = _selector()
    cands = [{"id": n, "path": f"ckpt-{i}", "step": 10 * i} for i, n in enumerate("abc")]
    path = write_report(
        sel,
        tmp_path,
        candidates=cands,
        timings={"fqe_s": 1.5},
        true_values=[1.0, 3.0, 0.0],
        metadata={"budget": 3},
    )
    data = json.loads(path.read_text())
    assert data["num_candidates"] == 3 and data["num_rollouts"] == 3
    rows = data["candidates"]
    assert [r["num_rollouts"] for r in rows] == [0, 2, 1]
    assert rows[1]["returns"] == [2.5, 2.7]
    assert rows[1]["mean_return"] == pytest.approx(2.6)
    assert rows[0]["ope"] == 1.0 and rows[0]["ope_stderr"] == pytest.approx(0.1)
    assert rows[2]["ope"] is None  # missing OPE is null, not nan
    assert rows[2]["path"] == "ckpt-2" and rows[2]["step"] == 20
    mean, std = sel.posterior()
    assert [r["posterior_mean"] for r in rows] == pytest.approx(mean.tolist())
    assert [r["posterior_std"] for r in rows] == pytest.approx(std.tolist())
    assert sum(r["probability_best"] for r in rows) == pytest.approx(1.0)
    rec = data["recommendation"]
    assert rec["index"] == int(mean.argmax()) and rec["name"] == "abc"[rec["index"]]
    assert rec["regret"] == pytest.approx(3.0 - [1.0, 3.0, 0.0][rec["index"]])
    assert data["timings"] == {"fqe_s": 1.5} and data["metadata"] == {"budget": 3}
    png = tmp_path / "report.png"
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_without_ope_or_rollouts(tmp_path):
    sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    data = report_data(sel)
    assert data["num_rollouts"] == 0
    assert all(r["ope"] is None and r["returns"] == [] for r in data["candidates"])
    write_report(sel, tmp_path)
    assert (tmp_path / "report.png").stat().st_size > 0


def test_report_checks_lengths(tmp_path):
    sel = _selector()
    with pytest.raises(ValueError, match="one `candidates` record per policy"):
        write_report(sel, tmp_path, candidates=[{}])
    with pytest.raises(ValueError, match="3 `true_values`"):
        write_report(sel, tmp_path, true_values=[1.0])
