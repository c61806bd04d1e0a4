"""Tests for torchrl_aops.integrations.main_job on the tiny (fast) swingup zoo."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

pytest.importorskip("dm_control")

from torchrl_aops.integrations import main_job  # noqa: E402
from torchrl_aops.integrations.zoo import snapshots as zoo_mod  # noqa: E402

from torchrl_aops.workflow.state.store import read_state  # noqa: E402


@pytest.fixture(scope="module")
def zoo_dir(tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("cache") / "zoo" / "cartpole_swingup"
    zoo_mod.build_zoo("cartpole_swingup", path, seed=0, fast=True)
    return path


@pytest.fixture(scope="module")
def first_run(zoo_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("main_job")
    result = main_job.run_main_job(budget=5, out=out, fast=True, zoo_dir=zoo_dir, progress=False)
    return out, result


def test_prints_the_comparison_and_writes_the_report(first_run):
    out, result = first_run
    text = result.text
    for needle in ("A-OPS", "OPE alone (FQE arg-max)", "uniform rollouts (5)", "Choice:", "regret"):
        assert needle in text, needle
    report = json.loads((out / "selection" / "report.json").read_text())
    assert (out / "selection" / "report.png").is_file()
    assert report["num_rollouts"] == 5
    k = report["num_candidates"]
    assert k == len(list((out / "checkpoints").glob("seed*/checkpoint-*"))) >= 4
    assert sum(r["num_rollouts"] for r in report["candidates"]) == 5
    # the report's true values are the zoo's, matched through the checkpoint paths
    summary = json.loads((out / "main_job.json").read_text())
    for row, cand in zip(report["candidates"], summary["candidates"], strict=True):
        assert row["path"] == cand["path"]
        assert row["true_value"] == pytest.approx(cand["true_value"])
        frames = int(row["path"].rsplit("-", 1)[1])
        assert cand["name"].endswith(f"_frames{frames:06d}")
    assert sum(len(c["uniform_returns"]) for c in summary["candidates"]) == 5
    state = read_state(out / "selection" / "state.db")
    assert state["config"]["env"] == "ZooEnv(name='cartpole_swingup', seed=0, max_steps=50)"


def test_regrets_are_computed_from_the_true_values(first_run, zoo_dir):
    _, result = first_run
    zoo = zoo_mod.load_zoo("cartpole_swingup", zoo_dir)
    best = float(zoo.true_values.max())
    truth = dict(zip(zoo.policy_names, zoo.true_values.tolist(), strict=True))
    comp = result.summary["comparison"]
    assert set(comp) == {"A-OPS", "OPE alone (FQE arg-max)", "uniform rollouts (5)"}
    for c in comp.values():
        assert c["true_value"] == pytest.approx(truth[c["name"]])
        assert c["regret"] == pytest.approx(best - truth[c["name"]])
        assert c["regret"] >= 0
    # OPE alone is the arg-max of the FQE column
    cands = result.summary["candidates"]
    ope_best = max(cands, key=lambda c: c["ope"])
    assert comp["OPE alone (FQE arg-max)"]["name"] == ope_best["name"]
    report = json.loads(result.report_path.read_text())
    assert comp["A-OPS"]["index"] == report["recommendation"]["index"]
    assert report["recommendation"]["regret"] == pytest.approx(comp["A-OPS"]["regret"])


def test_rerun_reuses_checkpoints_and_ope_cache(first_run, zoo_dir):
    out, result = first_run
    fqe_before = (out / "selection" / "fqe.json").read_text()
    again = main_job.run_main_job(
        budget=3, out=out, fast=True, zoo_dir=zoo_dir, progress=False, uniform=False
    )
    assert (out / "selection" / "fqe.json").read_text() == fqe_before
    assert again.summary["timings"]["select_fqe_s"] < 2.0
    assert [c["id"] for c in again.summary["candidates"]] == [
        c["id"] for c in result.summary["candidates"]
    ]
    assert json.loads(again.report_path.read_text())["num_rollouts"] == 3
    assert "uniform rollouts" not in " ".join(again.summary["comparison"])


def test_budget_must_be_positive(tmp_path):
    with pytest.raises(ValueError, match="`budget`"):
        main_job.run_main_job(budget=0, out=tmp_path, fast=True)


@pytest.mark.slow  # a whole main job in a fresh process
def test_module_runs_from_the_command_line(zoo_dir, tmp_path):
    env = {**os.environ, zoo_mod.CACHE_ENV_VAR: str(zoo_dir.parent.parent)}
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torchrl_aops.integrations.main_job",
            "--fast",
            "--budget",
            "4",
            "--out",
            str(tmp_path / "out"),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "uniform rollouts (4)" in proc.stdout and "Choice:" in proc.stdout
    assert "trained run" not in proc.stdout  # the cached zoo was reused, not rebuilt
    assert "INFO" not in proc.stdout + proc.stderr  # torchrl's lines only with --verbose
    assert (tmp_path / "out" / "selection" / "report.json").is_file()
