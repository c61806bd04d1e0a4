"""torchrl_aops.workflow.dataset: a dumped replay buffer read as tensors and JSON only."""

from __future__ import annotations

import json

import pytest
import torch
from aops_helpers import write_dataset

from torchrl_aops.workflow.dataset import dataset_id, load_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    write_dataset(root / "data", frames=300)
    return root


class _Marker:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.path),))


def test_dataset_prefetch_pickle_is_never_unpickled(inputs, tmp_path):
    # Failed before the fix: `rb.loads` unpickled prefetch.pkl (the marker appeared).
    import pickle
    import shutil

    data = tmp_path / "data"
    shutil.copytree(inputs / "data", data)
    marker = tmp_path / "PWNED"
    (data / "prefetch.pkl").write_bytes(pickle.dumps(_Marker(str(marker))))
    td = load_dataset(data)
    assert not marker.exists()
    assert td.shape == (300,) and td["observation"].shape == (300, 4)
    trusted = load_dataset(data, trust_pickles=True)  # the user's explicit trust: TorchRL's loader
    assert marker.exists()
    reference = trusted[:]
    assert set(td.keys(True, True)) == set(reference.keys(True, True))
    for key in td.keys(True, True):
        assert torch.equal(td[key], reference[key]), key


def test_dataset_with_a_pickled_leaf_is_refused_with_the_file_named(inputs, tmp_path):
    import shutil

    from tensordict import NonTensorData, TensorDict

    data = tmp_path / "data"
    shutil.copytree(inputs / "data", data)
    marker = tmp_path / "PWNED"
    TensorDict({"evil": NonTensorData(data=_Marker(str(marker)))}, []).memmap(tmp_path / "s")
    shutil.copytree(tmp_path / "s" / "evil", data / "storage" / "evil")
    meta = json.loads((data / "storage" / "meta.json").read_text())
    meta["evil"] = {"type": "NonTensorData"}
    (data / "storage" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"evil/other.pickle holds a pickled .*--trust-pickles"):
        load_dataset(data)
    assert not marker.exists()


def test_truncated_dataset_memmap_is_an_error_and_not_rewritten(inputs, tmp_path):
    # Failed before the fix: 300 rows, most of them zeros, and the file grown back on disk.
    import shutil

    data = tmp_path / "data"
    shutil.copytree(inputs / "data", data)
    victim = data / "storage" / "observation.memmap"
    victim.write_bytes(victim.read_bytes()[:100])
    mtime = victim.stat().st_mtime_ns
    for trust in (False, True):
        with pytest.raises(ValueError, match=r"observation.memmap is 100 bytes where its meta"):
            load_dataset(data, trust_pickles=trust)
    assert victim.stat().st_size == 100 and victim.stat().st_mtime_ns == mtime


def test_dataset_id_is_the_content_not_the_path(inputs, tmp_path):
    import shutil

    shutil.copytree(inputs / "data", tmp_path / "copy")
    write_dataset(tmp_path / "other", frames=300, seed=1)
    same = dataset_id(inputs / "data")
    assert dataset_id(tmp_path / "copy") == same == dataset_id(load_dataset(inputs / "data"))
    assert dataset_id(tmp_path / "other") != same


def test_not_a_dumped_buffer_is_refused(tmp_path):
    with pytest.raises(ValueError, match="to be a replay buffer directory written by"):
        load_dataset(tmp_path)
