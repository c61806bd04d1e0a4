"""Shared test fixtures."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

SHARED_DATA = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "active_ops_cartpole_swingup"
    / "cartpole_swingup.npz"
)
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """Import `benchmarks/<name>.py` (a script, not a package module) fresh."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while it runs
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def paper_data():
    """The released cartpole_swingup policy set, from ../shared, or skip."""
    if not SHARED_DATA.exists():
        pytest.skip(
            f"shared A-OPS data not found at {SHARED_DATA} "
            "(it lives beside the repository in ../shared)"
        )
    d = np.load(SHARED_DATA)
    return {k: d[k] for k in d.files}


def random_problem(k: int, seed: int, num_returns: int = 20, sources: int = 1):
    """Random distances (Euclidean points), OPE and returns."""
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(k, 3, generator=g, dtype=torch.float64)
    d = torch.cdist(pts, pts)
    ope = torch.randn(sources, k, generator=g, dtype=torch.float64) * 3 + 10
    idx = torch.randint(0, k, (num_returns,), generator=g).tolist()
    vals = (torch.randn(num_returns, generator=g, dtype=torch.float64) * 2 + 9).tolist()
    return d, ope, list(zip(idx, vals, strict=True))


@pytest.fixture(scope="session")
def suite_cache(tmp_path_factory):
    """A zoo cache (``$TORCHRL_AOPS_CACHE``) holding every suite task's fast zoo, built once.

    Returns `(cache root, {task: Zoo})`; the variable points at the root while the session
    runs (the suite benchmark finds the zoos there).
    """
    pytest.importorskip("dm_control")
    pytest.importorskip("gymnasium")
    from torchrl_aops.integrations.zoo.snapshots import CACHE_ENV_VAR
    from torchrl_aops.integrations.zoo.suite import CHOOSING_SET, HELD_OUT, get_suite_zoo

    root = tmp_path_factory.mktemp("suite-cache")
    old = os.environ.get(CACHE_ENV_VAR)
    os.environ[CACHE_ENV_VAR] = str(root)
    try:
        zoos = {name: get_suite_zoo(name, fast=True) for name in (*CHOOSING_SET, *HELD_OUT)}
        yield root, zoos
    finally:
        if old is None:
            os.environ.pop(CACHE_ENV_VAR, None)
        else:
            os.environ[CACHE_ENV_VAR] = old
