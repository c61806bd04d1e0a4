"""Shared test fixtures."""

from __future__ import annotations

import importlib.util
import os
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
