"""The paper benchmark's command line on a tiny run of the released data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED_DATA, load_benchmark


def _bench():
    return load_benchmark("paper_cartpole")


def test_tiny_run_writes_the_regret_of_each_method(paper_data, tmp_path):
    summary = _bench().main(
        [
            "--data", str(SHARED_DATA), "--experiments", "2", "--steps", "5",
            "--methods", "A-OPS (GP+UCB+OPE),Ind+UCB+OPE", "--no-plot", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert set(summary) == {"A-OPS (GP+UCB+OPE)", "Ind+UCB+OPE", "OPE alone"}
    saved = json.loads((tmp_path / "paper_cartpole_K50_s805_n2.json").read_text())
    true = paper_data["returns"].mean(1)
    gap = float(true.max() - true.min())
    assert saved["gap"] == pytest.approx(gap, rel=1e-6)
    for m, s in saved["regret"].items():
        mean = np.asarray(s["mean"])
        assert mean.shape == (5,), m
        assert (mean >= 0).all() and (mean <= gap).all(), m
    # The paired comparison: against the better of the others at each budget, and its mean
    # difference is the difference of the two means.
    paired = saved["paired_against_best_other"]
    assert [row["budget"] for row in paired] == [1, 5]
    for row in paired:
        b, other = row["budget"], row["against"]
        means = {
            m: s["mean"][b - 1] for m, s in saved["regret"].items() if m != "A-OPS (GP+UCB+OPE)"
        }
        assert other == min(means, key=means.get)
        aops = saved["regret"]["A-OPS (GP+UCB+OPE)"]["mean"][b - 1]
        assert row["diff"] == pytest.approx(aops - means[other], abs=1e-12)
        assert 0 <= row["aops_missed"] <= 2 and 0 <= row["other_missed"] <= 2
    # OPE alone does not learn from rollouts: the same regret after every one.
    ope_alone = np.asarray(saved["regret"]["OPE alone"]["mean"])
    assert np.allclose(ope_alone, ope_alone[0])


def test_released_replay_runs_on_the_same_experiments(paper_data, tmp_path):
    _bench().main(
        [
            "--data", str(SHARED_DATA), "--experiments", "2", "--steps", "3", "--released",
            "--methods", "A-OPS (GP+UCB+OPE)", "--no-plot", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    saved = json.loads((tmp_path / "paper_cartpole_K50_s805_n2.json").read_text())
    released = saved["regret"]["released recipe (replay)"]["mean"]
    aops = saved["regret"]["A-OPS (GP+UCB+OPE)"]["mean"]
    rows = saved["paired_against_released"]
    assert [r["budget"] for r in rows] == [1]
    assert rows[0]["diff"] == pytest.approx(aops[0] - released[0], abs=1e-9)
    # The replay is no ablation: the ordering check ignores it.
    against = {r["against"] for r in saved["paired_against_best_other"]}
    assert "released recipe (replay)" not in against


def test_unknown_method_names_the_argument(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        _bench().main(["--methods", "A-OPS", "--experiments", "1", "--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--methods" in err and "'A-OPS'" in err and "A-OPS (GP+UCB+OPE)" in err


def test_asynchronous_workers_run_and_one_worker_is_the_sequential_loop(paper_data, tmp_path):
    common = ["--data", str(SHARED_DATA), "--experiments", "2", "--steps", "6", "--no-plot"]
    sequential = _bench().main(
        [*common, "--methods", "A-OPS (GP+UCB+OPE)", "--out", str(tmp_path / "seq")]
    )
    summary = _bench().main([*common, "--workers", "1,3", "--out", str(tmp_path / "async")])
    assert set(summary) == {1, 3}
    # one worker: suggest, observe, suggest... exactly the sequential loop
    assert summary[1]["mean"] == pytest.approx(sequential["A-OPS (GP+UCB+OPE)"]["mean"])
    gap = float(paper_data["returns"].mean(1).max() - paper_data["returns"].mean(1).min())
    mean = np.asarray(summary[3]["mean"])
    assert mean.shape == (6,) and (mean >= 0).all() and (mean <= gap).all()
    saved = json.loads((tmp_path / "async" / "paper_cartpole_async_K50_s805_n2.json").read_text())
    assert saved["regret"]["3"]["mean"] == summary[3]["mean"]
