"""The calibration benchmark's command line on a tiny run of the released data."""

from __future__ import annotations

import json

from conftest import SHARED_DATA, load_benchmark


def test_tiny_run_checks_each_claim_against_the_truth(paper_data, tmp_path):
    bench = load_benchmark("calibration")
    args = ["--data", str(SHARED_DATA), "--experiments", "2", "--steps", "12"]
    args += ["--anytime-steps", "30", "--out", str(tmp_path)]
    results = bench.main(args)
    s = results["released"]
    # Every return of every run is one claim of P(best) and of P(epsilon-good) ...
    assert sum(n for _, n, _, _ in s["pbest"]) == 2 * 12
    assert sum(n for _, n, _, _ in s["pgood"]) == 2 * 12
    # ... and 3 quartiles x 50 candidates of P(value > V); the lowest claims are rarely right
    # and the highest mostly (a flipped comparison would show the opposite).
    above = {b: (n, held) for b, n, _, held in s["above"]}
    assert sum(n for n, _ in above.values()) == 2 * 12 * 3 * 50
    assert above["0.00-0.05"][1] < 0.3 and above["0.95-1.00"][1] > 0.7
    decisions = s["gate_decisions"]
    assert decisions["all"][0] == decisions["with returns"][0] + decisions["without"][0]
    for value in s["coverage"].values():
        assert 0.0 <= value <= 1.0
    for value in s["coverage_by_returns"].values():  # nan: no candidate had that many returns
        assert value != value or 0.0 <= value <= 1.0
    assert s["coverage"]["0.5"] <= s["coverage"]["0.9"]
    assert sorted(s["regret"]) == [1, 5, 10]
    for claimed, realised, se in s["regret"].values():
        assert claimed >= 0 and realised >= 0 and se >= 0
    for rule in ("bayes", "anytime"):
        assert 0 <= s["stops"][rule]["fired"] <= s["stops"][rule]["runs"] == 2
    saved = json.loads((tmp_path / "calibration_released_s5000_n2.json").read_text())
    assert saved["results"]["released"]["gate_095"][0] == s["gate_095"][0]
