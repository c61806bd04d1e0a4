"""The experiments of the paper's cartpole_swingup benchmark, shared by the benchmark scripts.

`paper_cartpole.py` (this package's methods), `reference_aops.py` (the released
recipe replayed) and `identification_bound.py` (oracles) all run the same
experiments: the authors' policy subsets, OPE values and common random return
draws. Defining them once here keeps the scripts from importing each other.
"""

from __future__ import annotations

import argparse
import random
from pathlib import Path

import numpy as np

from torchrl_aops import action_distances

DEFAULT_DATA = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "active_ops_cartpole_swingup"
    / "cartpole_swingup.npz"
)
BUDGETS = (1, 5, 10, 25, 50, 100)
# The authors' TensorFlow code on seeds 805-904 (regret, un-normalised).
REFERENCE = {
    "A-OPS (GP+UCB+OPE)": (3.17, 3.10, 3.03, 1.39, 0.65, 0.18),
    "GP+Uniform+OPE": (1.33, 4.49, 4.04, 3.36, 2.62, 1.58),
    "Ind+UCB+OPE": (2.40, 2.16, 2.01, 1.99, 1.99, 1.29),
    "Ind+Uniform+OPE": (7.35, 6.55, 6.36, 5.54, 4.39, 2.79),
}


def load(path: Path):
    data = np.load(path)
    return {k: data[k] for k in data.files}


def sample_policies(names: np.ndarray, k: int, seed: int) -> np.ndarray:
    """The authors' subset: `random.sample` of (name, ope) items, then sorted by name."""
    np.random.seed(seed)
    random.seed(seed)
    items = list(zip(names.tolist(), range(len(names)), strict=True))
    chosen = random.sample(items, k=k)
    return np.array([i for _, i in sorted(chosen)])


def experiments(data, num_policies: int, seed_offset: int, n: int, steps: int) -> dict:
    """The benchmark's experiments, stacked over `n`: subsets, distances, OPE, return draws.

    Experiment `i` samples with seed `seed_offset + i`; the j-th rollout of policy k draws
    `returns[i, k, draws[i, k, j]]`, the same for every method (common random numbers).
    """
    names, fqe, all_returns, actions = (
        data["policy_names"],
        data["fqe"],
        data["returns"],
        data["actions"],
    )
    all_true = all_returns.mean(1)
    out = {"distances": [], "ope": [], "returns": [], "draws": [], "true_mean": []}
    for i in range(n):
        seed = seed_offset + i
        idx = sample_policies(names, num_policies, seed)
        rng = np.random.default_rng(seed)
        out["draws"].append(rng.integers(0, all_returns.shape[1], size=(len(idx), steps)))
        out["distances"].append(action_distances(actions[idx]).double().numpy())
        out["ope"].append(fqe[idx].astype(np.float64))
        out["returns"].append(all_returns[idx])
        out["true_mean"].append(all_true[idx])
    return {key: np.stack(v) for key, v in out.items()}


def add_experiment_arguments(p: argparse.ArgumentParser) -> None:
    """The options that define the experiments (shared with `reference_aops.py`)."""
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--experiments", type=int, default=100)
    p.add_argument("--seed-offset", type=int, default=805)
    p.add_argument("--num-policies", "-K", type=int, default=50)
    p.add_argument("--steps", type=int, default=100)


def mean_se(curves) -> tuple[np.ndarray, np.ndarray]:
    """Mean regret curve and its standard error over the experiments (rows)."""
    arr = np.asarray(curves)
    mean = arr.mean(0)
    se = arr.std(0, ddof=1) / np.sqrt(len(arr)) if len(arr) > 1 else np.zeros_like(mean)
    return mean, se
