"""Tests for torchrl_aops.integrations.zoo.versions: the zoo cache is keyed by the library
versions. A zoo built under another simulator is rebuilt, and one saved before the versions
were recorded is adopted only under the lock's versions.

Small fakes only (a zoo.json, a planted lock); no zoo is built.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import pytest

pytest.importorskip("dm_control")
pytest.importorskip("gymnasium")

from torchrl_aops.integrations.zoo import offline as oz  # noqa: E402
from torchrl_aops.integrations.zoo import snapshots as zoo_mod  # noqa: E402
from torchrl_aops.integrations.zoo import suite as zs  # noqa: E402
from torchrl_aops.integrations.zoo import versions as v  # noqa: E402

HERE = {"mujoco": "4.2.0", "dm-control": "1.0.54", "gymnasium": "1.4.0", "torch": "2.13.0+cpu"}


def _lock(root: Path, **pins: str) -> Path:
    """A checkout's lock: constraints.txt as `pip freeze` writes it, the Makefile's torch pin."""
    root.mkdir(parents=True, exist_ok=True)
    pins = {"mujoco": "4.2.0", "dm_control": "1.0.54", "gymnasium": "1.4.0", **pins}
    lines = ["# the lock", "# Editable Git install with no remote (torchrl_aops==0.2.0.dev0)"]
    lines += [f"{name}=={pinned}" for name, pinned in pins.items() if name != "torch"]
    (root / "constraints.txt").write_text("\n".join(lines) + "\n")
    (root / "Makefile").write_text(f"TORCH  ?= torch=={pins.get('torch', '2.13.0')}\n")
    return root


def _zoo_dir(tmp_path: Path, meta: dict) -> Path:
    path = tmp_path / "zoo"
    path.mkdir(parents=True, exist_ok=True)
    (path / "zoo.json").write_text(json.dumps(meta))
    return path


def test_installed_versions_are_the_metadata_versions():
    import torch

    found = v.installed_versions()
    assert set(found) == {*v.KEYED_LIBRARIES, *v.RECORDED_LIBRARIES}
    assert found["torch"] == torch.__version__
    assert all(found[name] for name in v.KEYED_LIBRARIES)  # the envs extra is installed here


def test_the_lock_names_every_keyed_library(tmp_path):
    assert v.locked_versions(_lock(tmp_path, mujoco="4.1.0")) == {**HERE, "mujoco": "4.1.0",
                                                                  "torch": "2.13.0"}  # fmt: skip
    assert v.locked_versions(tmp_path / "no-checkout") is None
    # This checkout's own lock pins all four (the legacy rule reads it).
    assert set(v.locked_versions()) == set(v.KEYED_LIBRARIES)


def test_a_zoo_recorded_under_the_installed_versions_is_reused(tmp_path):
    meta = {"versions": {**HERE, "torchrl": "0.15.0"}}
    assert v.check_zoo_versions(_zoo_dir(tmp_path, meta), meta, installed=HERE) is None


@pytest.mark.parametrize(
    ("name", "built"), [("mujoco", "4.1.0"), ("dm-control", "1.0.53"), ("torch", "2.12.0+cpu")]
)
def test_a_zoo_recorded_under_another_version_is_not_reused_and_the_reason_names_it(
    tmp_path, name, built
):
    meta = {"versions": {**HERE, name: built}}
    reason = v.check_zoo_versions(_zoo_dir(tmp_path, meta), meta, installed=HERE)
    assert reason == f"it was built with {name} {built} (installed: {HERE[name]})"


def test_a_zoo_from_before_the_versions_is_adopted_under_the_lock_and_then_checked_exactly(
    tmp_path,
):
    root = _lock(tmp_path / "checkout")
    meta = {"name": "suite_finger_spin", "seed": 0}  # no versions at all (the suite's zoos)
    path = _zoo_dir(tmp_path, meta)
    assert v.check_zoo_versions(path, meta, installed=HERE, lock_root=root) is None
    saved = json.loads((path / "zoo.json").read_text())
    assert saved["versions"] == HERE and saved["name"] == "suite_finger_spin"
    assert "taken as the lock's (constraints.txt)" in saved["versions_adopted"]
    # Adopted: a later lock (and install) of another mujoco does not carry it along.
    newer = {**HERE, "mujoco": "4.3.0"}
    later = _lock(tmp_path / "later", mujoco="4.3.0")
    reason = v.check_zoo_versions(path, saved, installed=newer, lock_root=later)
    assert reason == "it was built with mujoco 4.2.0 (installed: 4.3.0)"


def test_a_zoo_from_before_the_versions_is_rebuilt_off_the_lock_or_without_one(tmp_path):
    meta = {"versions": {"torch": "2.13.0+cpu", "torchrl": "0.15.0"}}  # the main job's zoo
    path = _zoo_dir(tmp_path, meta)
    drifted = {**HERE, "mujoco": "4.3.0"}
    reason = v.check_zoo_versions(path, meta, installed=drifted, lock_root=_lock(tmp_path / "c"))
    assert reason == (
        "it was built before zoos recorded their simulator versions, so it counts as built with "
        "the lock's (constraints.txt): mujoco 4.2.0 (installed: 4.3.0)"
    )
    other_torch = {**HERE, "torch": "2.13.0+cu126"}  # the lock's torch, not the recorded build
    reason = v.check_zoo_versions(path, meta, installed=other_torch, lock_root=tmp_path / "c")
    assert reason == "it was built with torch 2.13.0+cpu (installed: 2.13.0+cu126)"
    reason = v.check_zoo_versions(path, meta, installed=HERE, lock_root=tmp_path / "none")
    assert "there is no lock" in reason and "mujoco, dm-control, gymnasium, torch" in reason
    assert json.loads((path / "zoo.json").read_text()) == meta  # nothing written


def _fake_cache(monkeypatch, module, load: str, build: str, info: dict) -> list:
    """`module`'s loader returns a zoo with `info`; its builder records that it was called."""
    built = []
    monkeypatch.setattr(module, load, lambda *a, **k: SimpleNamespace(info=info, path=None))
    monkeypatch.setattr(module, build, lambda *a, **k: built.append((a, k)) or "rebuilt")
    return built


def _snapshot_info(versions: dict) -> dict:
    cfg = json.loads(json.dumps(asdict(zoo_mod._BUILD_CONFIGS[("cartpole_swingup", True)])))
    return {"seed": 0, "train_config": cfg, "versions": versions}


def test_get_zoo_rebuilds_a_zoo_built_under_another_mujoco_and_says_why(tmp_path, monkeypatch):
    installed = v.installed_versions()
    info = _snapshot_info({**installed, "mujoco": "0.0.1"})
    path = _zoo_dir(tmp_path, info)
    built = _fake_cache(monkeypatch, zoo_mod, "load_zoo", "build_zoo", info)
    lines: list[str] = []
    assert zoo_mod.get_zoo("cartpole_swingup", path, fast=True, log=lines.append) == "rebuilt"
    assert len(built) == 1
    assert lines == [
        f"cartpole_swingup: not reusing the cached zoo at {path}: it was built with mujoco "
        f"0.0.1 (installed: {installed['mujoco']}); rebuilding it"
    ]
    with pytest.warns(UserWarning, match=r"built with mujoco 0\.0\.1"):  # without a log
        zoo_mod.get_zoo("cartpole_swingup", path, fast=True)
    info["versions"] = installed  # built here: loaded, not rebuilt
    assert zoo_mod.get_zoo("cartpole_swingup", path, fast=True).info is info
    assert len(built) == 2


def test_get_offline_zoo_and_get_suite_zoo_check_the_versions_too(tmp_path, monkeypatch):
    other = {**v.installed_versions(), "gymnasium": "0.29.1"}
    cfg = oz._config("deterministic", True)
    info = {"seed": 0, "build_config": json.loads(json.dumps(asdict(cfg))), "versions": other}
    built = _fake_cache(monkeypatch, oz, "load_offline_zoo", "build_offline_zoo", info)
    lines: list[str] = []
    path = _zoo_dir(tmp_path / "offline", info)
    assert oz.get_offline_zoo(path, fast=True, log=lines.append) == "rebuilt" and built
    assert "built with gymnasium 0.29.1" in lines[0]

    info = {"seed": 0, "build_config": zs._config(zs._task("cartpole_v1", True)), "versions": other}
    built = _fake_cache(monkeypatch, zs, "load_suite_zoo", "build_suite_zoo", info)
    path = _zoo_dir(tmp_path / "suite", info)
    assert zs.get_suite_zoo("cartpole_v1", path, fast=True, log=lines.append) == "rebuilt"
    assert built and lines[1].startswith(f"suite_cartpole_v1: not reusing the cached zoo at {path}")
