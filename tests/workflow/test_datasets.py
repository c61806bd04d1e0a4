"""One dispatch for `--dataset`: rb.dumps directories, registered schemes, module:function."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from aops_helpers import write_dataset
from tensordict import TensorDict

from torchrl_aops.workflow._cache import compute_fingerprints
from torchrl_aops.workflow.dataset import dataset_id
from torchrl_aops.workflow.datasets import (
    DatasetSource,
    dataset_schemes,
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
