"""The drift report: the packages off the lock and the main job's digits side by side (fakes
for both installs; no install, no main job)."""

from __future__ import annotations

import doctest

import pytest
from conftest import load_benchmark

pytest.importorskip("dm_control")


@pytest.fixture
def drift():
    return load_benchmark("drift")


def _summary(regret: float, top: float) -> dict:
    return {
        "candidates": [{"true_value": 0.734, "ope": 2.0}, {"true_value": top, "ope": None}],
        "comparison": {
            "A-OPS": {"name": "seed0_frames002000", "true_value": top - regret, "regret": regret},
            "OPE alone (FQE arg-max)": {"name": "seed1_frames000500", "true_value": 0.734,
                                        "regret": top - 0.734},
        },
    }  # fmt: skip


def test_the_examples_hold(drift):
    assert doctest.testmod(drift).failed == 0


def test_the_report_lists_what_moved_and_marks_each_digit_that_changed(drift, monkeypatch, capsys):
    lock = drift.read_lock(drift.ROOT)
    newest = {**lock, "mujoco": "9.9.9", "torch": lock["torch"] + "+cpu", "shiny-new-dep": "0.1",
              "pip": "99.0"}  # fmt: skip
    monkeypatch.setattr(drift, "installed", lambda python: newest if "drift" in python else lock)
    runs = []

    def fake_main_job(python, out, *, full, cache):
        runs.append((python, full, cache))
        return _summary(0.0, 19.45) if "drift" not in python else _summary(1.25, 10.72)

    monkeypatch.setattr(drift, "run_main_job", fake_main_job)
    assert drift.main(["--locked", "py-locked", "--newest", "py-drift"]) == 0
    out = capsys.readouterr().out
    assert "packages of the newest install not at the lock's version (2):" in out
    assert f"mujoco         {lock['mujoco']} -> 9.9.9" in out
    assert "shiny-new-dep  - -> 0.1" in out and "torch" not in out.split("digits")[0]
    lines = {line.split("  ")[0]: line for line in out.splitlines()}
    assert lines["true values"].split() == ["true", "values", "0.73..19.45", "0.73..10.72",
                                            "changed"]  # fmt: skip
    assert lines["A-OPS regret"].split()[-1] == "changed"
    assert not lines["A-OPS pick"].endswith("changed")
    assert lines["sum of true values"].split()[-3:] == ["20.184", "11.454", "changed"]
    assert lines["sum of FQE values"].split()[-2:] == ["2", "2"]
    assert runs == [("py-locked", False, None), ("py-drift", False, None)]


def test_a_run_that_fails_is_exit_1_and_full_gives_the_newest_its_own_cache(
    drift, monkeypatch, tmp_path, capsys
):
    import subprocess

    lock = drift.read_lock(drift.ROOT)
    monkeypatch.setattr(drift, "installed", lambda python: lock)
    caches = []

    def failing(python, out, *, full, cache):
        caches.append(cache)
        if "drift" in python:
            raise subprocess.CalledProcessError(2, [python, "-m", "main_job"])
        return _summary(0.0, 19.45)

    monkeypatch.setattr(drift, "run_main_job", failing)
    argv = ["--locked", "py", "--newest", "py-drift", "--full", "--newest-cache", str(tmp_path)]
    assert drift.main(argv) == 1
    assert caches == [None, tmp_path]
    assert "py-drift -m main_job exited 2" in capsys.readouterr().err
