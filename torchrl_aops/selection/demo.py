"""A short selection benchmark on the built-in synthetic policy set (no data needed).

python -m torchrl_aops.selection.demo --experiments 10 --policies 30 --budget 30
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from .acquisition import AcquisitionName
from .config import ModelName
from .distances import action_distances
from .selector import ActivePolicySelector
from .synthetic import make_policy_set

METHODS: dict[str, tuple[ModelName, AcquisitionName, bool]] = {
    "A-OPS (GP+UCB+OPE)": ("gp", "ucb", True),
    "GP+Uniform+OPE": ("gp", "uniform", True),
    "Ind+UCB+OPE": ("independent", "ucb", True),
    "GP+UCB (no OPE)": ("gp", "ucb", False),
}


def run(
    experiments: int = 10, policies: int = 30, budget: int = 30, seed: int = 0
) -> dict[str, np.ndarray]:
    """Normalised simple regret `(experiments, budget)` of each method, and of OPE alone."""
    out: dict[str, list] = {m: [] for m in METHODS}
    out["OPE alone"] = []
    for e in range(experiments):
        ps = make_policy_set(policies, seed=seed + e)
        gap = ps.true_values.max() - ps.true_values.min()
        dist = action_distances(ps.actions)
        best = ps.true_values.max()
        out["OPE alone"].append(np.full(budget, (best - ps.true_values[np.argmax(ps.ope)]) / gap))
        for name, (model, acq, use_ope) in METHODS.items():
            rng = np.random.default_rng(1000 + e)
            sel = ActivePolicySelector(
                dist, ope=ps.ope if use_ope else None, model=model, acquisition=acq, seed=e
            )
            regrets = []
            for _ in range(budget):
                k = sel.suggest()
                sel.observe(k, ps.rollout(k, rng))
                regrets.append((best - ps.true_values[sel.recommend()]) / gap)
            out[name].append(regrets)
    return {k: np.asarray(v) for k, v in out.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="A-OPS on a synthetic policy set: regret by budget.")
    p.add_argument("--experiments", type=int, default=10)
    p.add_argument("--policies", type=int, default=30)
    p.add_argument("--budget", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    t0 = time.time()
    res = run(args.experiments, args.policies, args.budget, args.seed)
    budgets = [b for b in (1, 5, 10, 20, 30, 50, 100) if b <= args.budget]
    print(
        f"Normalised simple regret on a synthetic set of {args.policies} policies "
        f"(mean ± s.e. over {args.experiments} experiments; lower is better)"
    )
    print(f"{'method':22s}" + "".join(f"{b:>13d}" for b in budgets))
    for name, arr in res.items():
        m = arr.mean(0)
        se = arr.std(0, ddof=1) / np.sqrt(len(arr)) if len(arr) > 1 else np.zeros_like(m)
        print(f"{name:22s}" + "".join(f"{m[b - 1]:7.3f}±{se[b - 1]:.3f}" for b in budgets))
    print(f"({time.time() - t0:.1f} s)")


if __name__ == "__main__":
    main()
