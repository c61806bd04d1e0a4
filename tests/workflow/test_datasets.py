"""torchrl_aops.workflow.datasets: the one `--dataset` dispatch, the safe reader, the content hash.

The dispatch takes rb.dumps directories, registered schemes and module:function loaders; a
dumped replay buffer is read as tensors and JSON only.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest
import torch
from aops_helpers import write_dataset
from tensordict import TensorDict

from torchrl_aops.workflow import datasets
from torchrl_aops.workflow._cache import compute_fingerprints
from torchrl_aops.workflow.datasets import (
    DatasetSource,
    dataset_id,
    dataset_schemes,
    load_dataset,
    resolve_dataset,
)


def transitions() -> TensorDict:
    """A `module:function` loader: a TensorDict of 50 CartPole-like transitions."""
    g = torch.Generator().manual_seed(0)
    n = 50
    return TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g),
            "action": torch.nn.functional.one_hot(torch.arange(n) % 2, 2),
            "is_init": (torch.arange(n) % 10 == 0).reshape(n, 1),
            "next": {
                "observation": torch.randn(n, 4, generator=g),
                "reward": torch.ones(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def not_data() -> int:
    return 3


LOADER = str(Path(__file__).resolve()) + ":transitions"


def test_mcap_scheme_is_registered_by_entry_point():
    assert "mcap" in dataset_schemes()


def test_rb_dumps_directory_and_missing_path(tmp_path):
    write_dataset(tmp_path / "data", frames=30)
    assert resolve_dataset(str(tmp_path / "data")) == tmp_path / "data"
    with pytest.raises(ValueError, match="existing `rb.dumps` directory.*schemes: 'mcap:...'"):
        resolve_dataset(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="options such as --mcap-spec go with 'mcap:PATH'"):
        resolve_dataset(str(tmp_path / "data"), options={"spec": "x.toml"})


def test_module_function_keyed_by_content(tmp_path):
    src = resolve_dataset(LOADER)
    assert isinstance(src, DatasetSource) and src.cache_key == dataset_id(transitions())
    assert src.load().shape == (50,)
    policy = __import__("aops_helpers").make_policy()
    d1 = compute_fingerprints(["a"], [policy], src, tmp_path, num_states=20)
    mtime = (tmp_path / "fingerprints.pt").stat().st_mtime_ns
    d2 = compute_fingerprints(["a"], [policy], resolve_dataset(LOADER), tmp_path, num_states=20)
    assert torch.equal(d1, d2)
    assert (tmp_path / "fingerprints.pt").stat().st_mtime_ns == mtime  # a cache hit


def test_bad_loaders():
    with pytest.raises(TypeError, match="ReplayBuffer or a TensorDict of transitions, got int"):
        resolve_dataset(str(Path(__file__).resolve()) + ":not_data")
    with pytest.raises(ValueError, match="'module:function' loader, got 'no_such_mod:f'"):
        resolve_dataset("no_such_mod:f")
    with pytest.raises(ValueError, match="Expected an MCAP spec for dataset 'mcap:x.mcap'"):
        resolve_dataset("mcap:x.mcap")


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


def test_the_old_module_path_is_this_module_with_a_deprecation_warning():
    sys.modules.pop("torchrl_aops.workflow.dataset", None)
    with pytest.warns(DeprecationWarning, match="moved to `torchrl_aops.workflow.datasets`"):
        old = importlib.import_module("torchrl_aops.workflow.dataset")
    assert old is datasets and old.load_dataset is load_dataset
    assert datasets.__spec__.name == "torchrl_aops.workflow.datasets"  # its own, not the alias's
