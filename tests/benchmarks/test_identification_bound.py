"""The identification-bound benchmark: its oracle, and its split of saved regret curves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED_DATA, load_benchmark


@pytest.fixture(scope="module")
def bound():
    return load_benchmark("identification_bound")


def _two_policies(sd: float, n: int = 5000):
    rng = np.random.default_rng(0)
    noise = sd * rng.standard_normal((2, n))
    returns = np.stack([1.0 + noise[0], noise[1], -np.ones(n)])
    return returns, returns.mean(1)


@pytest.mark.parametrize("allocation", ["uniform", "halving"])
def test_oracle_regret_falls_with_the_budget_and_is_zero_when_told_the_best(bound, allocation):
    returns, true = _two_policies(sd=1.0)
    rng = np.random.default_rng(1)
    assert bound.oracle_top_m(returns, true, 1, 10, 50, rng, allocation) == 0.0
    # Noiseless returns: one each identifies the best.
    steady, steady_true = _two_policies(sd=0.0)
    assert bound.oracle_top_m(steady, steady_true, 3, 12, 10, rng, allocation) == 0.0
    gap = true[0] - true[1]
    few = bound.oracle_top_m(returns, true, 2, 2, 4000, rng, allocation)
    many = bound.oracle_top_m(returns, true, 2, 200, 4000, rng, allocation)
    # One return each: wrong with probability Phi(-gap / sqrt(2)) ~ 0.24.
    assert few == pytest.approx(0.24 * gap, abs=0.05)
    assert many < 0.01 * gap


def test_oracle_without_a_return_guesses_at_random(bound):
    # Too small a budget for one return each: ties must not fall to the true order.
    returns, true = _two_policies(sd=1.0)
    rng = np.random.default_rng(2)
    for allocation in ("uniform", "halving"):
        regret = bound.oracle_top_m(returns, true, 3, 2, 4000, rng, allocation)
        assert regret == pytest.approx(true[0] - true.mean(), abs=0.05), allocation


def test_oracle_rejects_bad_arguments(bound):
    returns, true = _two_policies(sd=1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="`m`"):
        bound.oracle_top_m(returns, true, 0, 10, 5, rng)
    with pytest.raises(ValueError, match="`allocation`.*'greedy'"):
        bound.oracle_top_m(returns, true, 2, 10, 5, rng, "greedy")


def test_splits_saved_curves_by_the_kind_of_best_policy(paper_data, bound, tmp_path):
    load_benchmark("paper_cartpole").main(
        [
            "--data", str(SHARED_DATA), "--experiments", "4", "--steps", "5", "-K", "20",
            "--methods", "Ind+UCB+OPE", "--no-plot", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    saved = tmp_path / "paper_cartpole_K20_s805_n4.json"
    out = bound.main(
        [
            "--data", str(SHARED_DATA), "--experiments", "4", "--steps", "5", "-K", "20",
            "--top", "1,2", "--repeats", "20", "--curves", str(saved),
        ]
    )  # fmt: skip
    steady = np.asarray(out["steady"])
    true = paper_data["returns"].mean(1)
    sd = paper_data["returns"].std(1)
    assert steady.shape == (4,)
    curves = json.loads(saved.read_text())["regret"]
    for name, groups in out["methods"].items():
        c = np.asarray(curves[name]["curves"])[:, [0, 4]]
        assert groups["all"] == pytest.approx(c.mean(0).tolist())
        for g, mask in (("steady best", steady), ("erratic best", ~steady)):
            if mask.any():
                assert groups[g] == pytest.approx(c[mask].mean(0).tolist())
    assert out["oracle"]["uniform"][1]["all"] == [0.0, 0.0]
    assert all(0 <= v <= true.max() - true.min() for v in out["oracle"]["halving"][2]["all"])
    # The steady flag is the best policy's return spread.
    sample = load_benchmark("paper_experiments").sample_policies
    for i in range(4):
        idx = sample(paper_data["policy_names"], 20, 805 + i)
        assert steady[i] == (sd[idx][np.argmax(true[idx])] < 1.0)


def test_curves_from_other_experiments_are_rejected(paper_data, bound, tmp_path):
    path = tmp_path / "other.json"
    path.write_text(json.dumps({"regret": {"x": {"curves": [[0.0] * 5] * 3}}}))
    with pytest.raises(SystemExit, match="--curves.*3 experiments, expected 2"):
        bound.main(
            ["--data", str(SHARED_DATA), "--experiments", "2", "--steps", "5", "--top", "1",
             "--repeats", "2", "--curves", str(path)]
        )  # fmt: skip


@pytest.mark.parametrize("top", ["0,2", "two", ""])
def test_bad_top_names_the_argument(bound, top, capsys):
    with pytest.raises(SystemExit) as e:
        bound.main(["--top", top, "--data", str(SHARED_DATA)])
    assert e.value.code == 2
    assert "--top" in capsys.readouterr().err
