"""The main job's zoo shipped prebuilt in the checkout (`data/zoo/`): its manifest holds, it
is installed into an empty cache instead of trained, and a changed file is refused."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

pytest.importorskip("dm_control")

from torchrl_aops.integrations.zoo import prebuilt  # noqa: E402
from torchrl_aops.integrations.zoo import snapshots as zoo_mod  # noqa: E402

NAME = "cartpole_swingup"


def _no_build(*args, **kwargs):
    raise AssertionError("the zoo was trained, not taken from the prebuilt copy")


def test_the_shipped_zoo_matches_its_manifest_and_holds_tensors_and_json_only():
    path = prebuilt.prebuilt_dir(NAME)
    assert path is not None, "the checkout ships data/zoo/cartpole_swingup"
    assert prebuilt.verify(path) == []
    files = json.loads((path / prebuilt.MANIFEST).read_text())["files"]
    assert {p.rsplit(".", 1)[1] for p in files} == {"pt", "memmap", "json"}
    meta = json.loads((path / "zoo.json").read_text())
    assert meta["name"] == NAME and meta["seed"] == 0 and not meta["fast"]
    assert len(meta["policies"]) == 24 and meta["dataset"]["size"] == 100_000


def test_get_zoo_installs_it_into_an_empty_cache_instead_of_training(tmp_path, monkeypatch):
    monkeypatch.setattr(zoo_mod, "build_zoo", _no_build)
    said: list[str] = []
    zoo = zoo_mod.get_zoo(NAME, tmp_path / "cache" / NAME, log=said.append)
    assert any("copied the prebuilt zoo" in line for line in said)
    tv = json.loads((prebuilt.prebuilt_dir(NAME) / "true_values.json").read_text())
    assert torch.allclose(
        zoo.true_values,
        torch.tensor([p["mean"] for p in tv["policies"]], dtype=zoo.true_values.dtype),
    )
    assert len(zoo.policies) == 24 and len(zoo.dataset) == 100_000
    assert prebuilt.verify(zoo.path) != []  # the cache copy has no manifest: it is a cache


def test_a_changed_file_is_refused_and_the_zoo_built(tmp_path, monkeypatch):
    root = tmp_path / "shipped"
    shutil.copytree(prebuilt.prebuilt_dir(NAME), root / NAME)
    target = root / NAME / "true_values.json"
    target.write_text(target.read_text().replace('"mean": ', '"mean": 1', 1))
    problems = prebuilt.verify(root / NAME)
    assert problems == ["true_values.json: its content is not the manifest's"]
    (root / NAME / "extra.pkl").write_bytes(b"\x80\x04N.")
    assert "extra.pkl: not in the manifest" in prebuilt.verify(root / NAME)
    said: list[str] = []
    dest = tmp_path / "cache" / NAME
    assert not prebuilt.install_prebuilt(NAME, dest, root=root, log=said.append)
    assert not dest.exists() and "not using the prebuilt zoo" in said[0]


def test_a_cache_that_holds_anything_is_left_alone(tmp_path):
    dest = tmp_path / NAME
    dest.mkdir()
    (dest / "notes.txt").write_text("mine")
    assert not prebuilt.install_prebuilt(NAME, dest)
    assert [p.name for p in dest.iterdir()] == ["notes.txt"]
    assert prebuilt.prebuilt_dir(NAME, root=tmp_path / "nowhere") is None  # an installed wheel


def test_ship_writes_tensors_and_json_with_their_hashes(tmp_path):
    built = tmp_path / "built"
    (built / "dataset" / "storage").mkdir(parents=True)
    (built / "zoo.json").write_text('{"name": "z"}')
    (built / "dataset" / "storage" / "x.memmap").write_bytes(bytes(range(16)))
    (built / "dataset" / "prefetch.pkl").write_bytes(b"\x80\x04N.")  # never shipped
    out = prebuilt.ship("z", built, root=tmp_path / "data")
    manifest = json.loads((out / prebuilt.MANIFEST).read_text())
    assert sorted(manifest["files"]) == ["dataset/storage/x.memmap", "zoo.json"]
    assert manifest["rebuild"] == "python benchmarks/build_zoo.py --zoo z --ship"
    assert prebuilt.verify(out) == [] and not (out / "dataset" / "prefetch.pkl").exists()
    with pytest.raises(Exception, match="Expected a built zoo"):
        prebuilt.ship("z", tmp_path / "empty", root=tmp_path / "data")
