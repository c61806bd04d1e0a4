"""The suite benchmark: its replay on every task's fast zoo, and its pieces on hand-worked cases."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import load_benchmark


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("suite")


@pytest.mark.slow  # builds every fast zoo
def test_the_suite_replays_every_fast_zoo(bench, suite_cache, tmp_path):
    root, zoos = suite_cache
    out = bench.main(["--fast", "--fqe-steps", "20", "--experiments", "2", "--ope", "fqe",
                      "--out", str(tmp_path), "--plot", str(tmp_path / "suite.png")])  # fmt: skip
    assert set(out["tasks"]) == set(zoos) and (tmp_path / "suite.png").stat().st_size > 0
    saved = json.loads((tmp_path / "suite_fast_s0_n2.json").read_text())
    assert set(saved["tasks"]) == set(zoos)
    for name, r in out["tasks"].items():
        zoo = zoos[name]
        truth = zoo.true_values.numpy()
        k = len(truth)
        assert r["K"] == k and set(r["ope"]) == {"spearman", "regret@1", "regret@5", "abs_error"}
        assert set(r["regret"]) == {"OPE alone", "uniform", *bench.methods(), bench.LCB}
        for m, curve in r["regret"].items():
            assert len(curve["mean"]) == 4 * k, (name, m)
            assert all(0.0 <= v <= 1.0 + 1e-9 for v in curve["mean"]), (name, m)
        # FQE was fitted once, cached beside the zoos; OPE alone is its arg-max's regret
        (cache,) = (root / "zoo" / "fqe").glob(f"offline_zoo_inputs_{zoo.name}_fast_*.json")
        fqe = np.asarray(json.loads(cache.read_text())["fqe"])
        gap = truth.max() - truth.min()
        expected = (truth.max() - truth[np.argmax(fqe)]) / gap if gap > 0 else 0.0
        assert r["regret"]["OPE alone"]["mean"][0] == pytest.approx(expected)
        if gap == 0:
            assert r["status"] == "no gap"
    assert out["tasks"]["cartpole_v1"]["held_out"] and not out["tasks"]["walker_stand"]["held_out"]
    # Two halves run apart, then merged: the same means as the run of all, with no replay.
    half = tmp_path / "half.json"
    half.write_text(json.dumps({"tasks": {"cartpole_v1": saved["tasks"]["cartpole_v1"]}}))
    whole = str(tmp_path / "suite_fast_s0_n2.json")
    merged = bench.main(["--merge", str(half), whole, "--out", str(tmp_path / "merged"),
                         "--plot", str(tmp_path / "merged.png")])  # fmt: skip
    assert merged["held_out_mean"] == saved["held_out_mean"]
    assert merged["accepted_mean"] == saved["accepted_mean"]
    # What the episodes alone allow, per accepted task, from its stored returns: an oracle told
    # the best two can at worst pick the second best; told nothing it is a real selection.
    accepted = {t for t, r in out["tasks"].items() if r["status"] == "accepted"}
    assert set(out["bounds"]) == accepted and merged["bounds"] == out["bounds"]
    for name, rows in out["bounds"].items():
        truth = np.sort(zoos[name].true_values.numpy())
        gap = truth[-1] - truth[0]
        told_nothing = rows[bench.TOLD_NOTHING]
        assert len(told_nothing) == 4 and all(0 <= v <= 1 for v in told_nothing)
        assert max(rows["oracle told the best 2"]) <= (truth[-1] - truth[-2]) / gap + 1e-12


@pytest.mark.slow  # builds every fast zoo
def test_the_suite_fuses_the_model_based_estimate(bench, suite_cache, tmp_path):
    root, zoos = suite_cache
    out = bench.main(["--fast", "--fqe-steps", "20", "--model-steps", "20", "--experiments", "2",
                      "--tasks", "reacher_easy", "--out", str(tmp_path), "--plot",
                      str(tmp_path / "suite.png")])  # fmt: skip
    r = out["tasks"]["reacher_easy"]
    zoo = zoos["reacher_easy"]
    truth = zoo.true_values.numpy()
    assert set(r["ope_sources"]) == {"fqe", "model"} and r["ope_sources"]["fqe"] == r["ope"]
    rows = {"OPE alone (model)", "A-OPS (model)", "A-OPS (fqe+model)"}
    assert set(r["regret"]) == {"OPE alone", "uniform", *bench.methods(), bench.LCB, *rows}
    (cache,) = (root / "zoo" / "fqe").glob(f"offline_zoo_model_{zoo.name}_fast_*.json")
    model = np.asarray(json.loads(cache.read_text())["inputs"]["model"])
    gap = truth.max() - truth.min()
    expected = (truth.max() - truth[np.argmax(model)]) / gap if gap > 0 else 0.0
    assert r["regret"]["OPE alone (model)"]["mean"] == pytest.approx([expected] * 4 * len(truth))
    assert r["ope_sources"]["model"] == pytest.approx(bench.ope_quality(truth, model), nan_ok=True)
    assert len(r["regret"]["A-OPS (fqe+model)"]["mean"]) == 4 * len(truth)
    # "A-OPS (model)" is A-OPS with the model's values as its only OPE, on the same draws.
    (fqe_cache,) = (root / "zoo" / "fqe").glob(f"offline_zoo_inputs_{zoo.name}_fast_*.json")
    dist = np.asarray(json.loads(fqe_cache.read_text())["distances"])
    returns, k = zoo.episode_returns.numpy(), len(truth)
    curves = []
    for seed in (0, 1):
        draws = np.random.default_rng(seed).integers(0, returns.shape[1], size=(k, 4 * k))
        reg, _ = bench.run_method(
            "gp", "ucb", True, dist, model, returns, draws, truth, 4 * k, seed
        )
        curves.append(np.asarray(reg) / (gap if gap > 0 else 1.0))
    assert r["regret"]["A-OPS (model)"]["mean"] == pytest.approx(np.mean(curves, 0).tolist())


def test_ope_quality_in_dope_terms_on_a_hand_worked_case(bench):
    truth = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 10.0])  # gap 10
    ope = np.array([9.0, 8.0, 7.0, 6.0, 5.0, 1.0, 0.0])  # the best ranked last
    q = bench.ope_quality(truth, ope)
    assert q["regret@1"] == pytest.approx(1.0)  # picks the worst
    assert q["regret@5"] == pytest.approx(0.6)  # best of the top five by OPE: 4
    assert q["abs_error"] == pytest.approx(np.abs(ope - truth).mean() / 10)
    assert q["spearman"] == pytest.approx(-1.0)


def test_the_verdict_rejects_an_easy_and_a_noisy_zoo(bench):
    k = 4
    easy = np.repeat(np.array([[3.0], [2.0], [1.0], [0.0]]), 5, axis=1)  # no noise
    curves = {"uniform": [[1.0] * 3 + [0.0] * (4 * k - 3)] * 3}
    assert bench.verdict(easy.mean(1), easy, curves, k, 0).startswith("easy")
    rng = np.random.default_rng(0)
    noisy = np.array([[0.1], [0.0], [0.0], [0.0]]) + 50 * rng.standard_normal((4, 200))
    noisy -= noisy.mean(1, keepdims=True) - np.array([[0.1], [0.0], [0.0], [0.0]])
    # told the best two, the oracle still guesses between them (regret 0 or 1): about 0.5,
    # no better than uniform's 0.475 ± 0.025
    curves = {"uniform": [[0.5] * (4 * k), [0.45] * (4 * k)]}
    assert bench.verdict(noisy.mean(1), noisy, curves, k, 0).startswith("noisy")
    steady = easy + 0.5 * rng.standard_normal(easy.shape)
    curves = {"uniform": [[0.5] * (4 * k), [0.4] * (4 * k)]}
    assert bench.verdict(steady.mean(1), steady, curves, k, 0) == "accepted"
    flat = np.zeros((4, 5))
    assert bench.verdict(flat.mean(1), flat, curves, k, 0) == "no gap"


def test_the_across_task_mean_combines_the_tasks_standard_errors(bench):
    def task(k, level, se, held_out=True, status="accepted"):
        curve = {"mean": [level] * (4 * k), "se": [se] * (4 * k)}
        return {"K": k, "held_out": held_out, "status": status,
                "regret": {"A": curve, "B": curve}}  # fmt: skip

    results = {"a": task(2, 0.2, 0.03), "b": task(4, 0.4, 0.04), "c": task(2, 0.9, 0.1, False),
               "d": task(2, 0.0, 0.0, status="easy")}  # fmt: skip
    held = bench.across_tasks(results, held_out_only=True)
    assert held["tasks"] == ["a", "b"]
    assert held["regret"]["A"]["mean"] == pytest.approx([0.3] * 6)
    assert held["regret"]["A"]["se"] == pytest.approx([0.025] * 6)  # sqrt(.03² + .04²) / 2
    assert bench.across_tasks(results, held_out_only=False)["tasks"] == ["a", "b", "c"]


def test_the_bar_on_the_held_out_mean_names_each_failing_budget(bench):
    def curve(values, se=0.01):
        return {"mean": values, "se": [se] * len(values)}

    mean = {"budgets": ["1", "2", "K/2", "K", "2K", "4K"], "regret": {
        bench.DEFAULT: curve([0.5, 0.3, 0.2, 0.1, 0.05, 0.02]),
        "OPE alone": curve([0.4] * 6),
        "uniform": curve([0.9, 0.8, 0.6, 0.1, 0.065, 0.05]),
    }}  # fmt: skip
    lines = bench.criteria(mean)
    failing = [line for line in lines if line.startswith("FAILS")]
    # ties with uniform at K (0.1 vs 0.1), within the s.e. at 2K (0.05 + 0.01 > 0.065 - 0.01)
    assert [line.split(" at ")[-1] for line in failing] == ["K", "2K"]
    assert lines[-1] == f"holds: {bench.DEFAULT} at 4K at most half of uniform's"  # 0.02 <= 0.025
    assert len(lines) == 5 + 4 + 1 and bench.criteria({}) == []
    # Every A-OPS row is held to the same tests; the default fails two, a row below all passes.
    mean["regret"]["better"] = curve([0.3, 0.2, 0.1, 0.05, 0.02, 0.01])
    mean["regret"]["worse at 4K"] = curve([0.3, 0.2, 0.1, 0.05, 0.02, 0.03])  # above 0.025
    assert bench.rows_meeting_the_bar(mean) == ["better"]
    assert bench.rows_meeting_the_bar({}) == []
