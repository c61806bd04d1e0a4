"""How much regret rollouts alone allow: an oracle told the top policies; regret by the best.

On the released cartpole_swingup policies a candidate set's best policy is
either steady (return standard deviation below `--steady-sd`, e.g. the 31.02
policy with sd 0.05) or erratic (sd 3-5, with a rival within about one return
point). When it is erratic, no selector can tell it from its rivals in a few
dozen rollouts. This script measures that limit on the benchmark's own
experiments (`paper_experiments.experiments`):

- an oracle that is *told* which `m` policies are the best `m` and spends the
  budget on them alone, split evenly (`b // m` returns each) or by sequential
  halving, recommending the highest sample mean (its regret after `b`
  rollouts, averaged over `--repeats` draws, ties broken at random);
- with `--curves`, the regret of each method saved by `paper_cartpole.py`
  (or `reference_aops.py`) on the same experiments, split into the experiments
  whose best policy is steady and those where it is erratic.

    python benchmarks/identification_bound.py -K 20 --experiments 100
    python benchmarks/identification_bound.py -K 20 --experiments 100 \\
        --curves benchmarks/results/paper_cartpole_K20_s805_n100.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_experiments import BUDGETS, add_experiment_arguments, experiments, load  # noqa: E402

ALLOCATIONS = {
    "uniform": "the budget split evenly over them",
    "halving": "sequential halving over them",
}


def oracle_top_m(
    returns, true_mean, m: int, budget: int, repeats: int, rng, allocation: str = "uniform"
) -> float:
    """Mean regret of an oracle told the best `m` policies, recommending the best sample mean.

    Args:
        returns: `(K, N)` recorded returns of each policy.
        true_mean: `(K,)` true values.
        m: how many of the best policies the oracle is told.
        budget: rollouts in all.
        repeats: independent draws of the returns averaged over.
        rng: a `numpy.random.Generator`.
        allocation: `"uniform"` (`budget // m` returns each) or `"halving"`
            (sequential halving, Karnin et al. 2013: `ceil(log2 m)` rounds, each
            spending an equal share of the budget evenly on the policies left and
            keeping the better half by sample mean; near-optimal for a fixed budget).
    """
    if m < 1:
        raise ValueError(f"Expected `m` >= 1, got {m}.")
    if allocation not in ALLOCATIONS:
        raise ValueError(f"Expected `allocation` in {tuple(ALLOCATIONS)}, got {allocation!r}.")
    top = np.argsort(true_mean)[::-1][:m]
    rounds = max(1, math.ceil(math.log2(m))) if allocation == "halving" else 1
    alive = np.ones((repeats, m), dtype=bool)
    sums, counts = np.zeros((repeats, m)), np.zeros((repeats, m))
    rows = np.arange(repeats)[:, None]
    for r in range(rounds):
        left = int(alive[0].sum())
        per = budget // (left * rounds)
        if per > 0:
            draws = rng.integers(0, returns.shape[1], size=(repeats, m, per))
            sums += alive * returns[top[None, :, None], draws].sum(-1)
            counts += alive * per
        # Ties (no return yet) are broken at random, not in favour of the true order.
        means = np.where(alive, sums / np.maximum(counts, 1) + 1e-9 * rng.random(alive.shape),
                         -np.inf)  # fmt: skip
        if r < rounds - 1:
            keep = np.argsort(-means, axis=1)[:, : math.ceil(left / 2)]
            alive = np.zeros_like(alive)
            alive[rows, keep] = True
    pick = top[means.argmax(-1)]
    return float((true_mean.max() - true_mean[pick]).mean())


def best_is_steady(returns, true_mean, steady_sd: float) -> np.ndarray:
    """`(n,)` whether each experiment's best policy has return sd below `steady_sd`."""
    best = true_mean.argmax(-1)
    sd = returns.std(-1)
    return sd[np.arange(len(best)), best] < steady_sd


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_experiment_arguments(p)
    p.add_argument("--top", default="1,2,3,4,5", help="comma-separated numbers m of policies")
    p.add_argument("--repeats", type=int, default=200, help="return draws per experiment")
    p.add_argument("--steady-sd", type=float, default=1.0, help="return sd of a steady best")
    p.add_argument(
        "--curves", type=Path, nargs="*", default=[],
        help="JSON files saved by paper_cartpole.py / reference_aops.py on these experiments",
    )  # fmt: skip
    p.add_argument(
        "--allocation", nargs="+", default=["uniform", "halving"], choices=list(ALLOCATIONS)
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        tops = [int(m) for m in args.top.split(",")]
    except ValueError:
        p.error(f"--top: expected comma-separated integers, got {args.top!r}")
    if not tops or min(tops) < 1:
        p.error(f"--top: expected integers >= 1, got {args.top!r}")
    if args.repeats < 1:
        p.error(f"--repeats: expected >= 1, got {args.repeats}")
    if not args.data.exists():
        raise SystemExit(f"error: data file {args.data} not found; pass --data PATH.")
    ex = experiments(load(args.data), args.num_policies, args.seed_offset, args.experiments,
                     args.steps)  # fmt: skip
    returns, true_mean = ex["returns"], ex["true_mean"]
    steady = best_is_steady(returns, true_mean, args.steady_sd)
    groups = {"all": np.ones_like(steady), "steady best": steady, "erratic best": ~steady}
    budgets = [b for b in BUDGETS if b <= args.steps]
    print(
        f"K={args.num_policies}, seeds {args.seed_offset}-{args.seed_offset + args.experiments - 1}"
        f": best policy steady (return sd < {args.steady_sd}) in {int(steady.sum())}, erratic in "
        f"{int((~steady).sum())} of {args.experiments} experiments"
    )
    header = f"{'':34s}" + "".join(f"{b:>8d}" for b in budgets)
    rng = np.random.default_rng(args.seed)
    out = {"steady": steady.tolist(), "oracle": {}, "methods": {}}
    for allocation in args.allocation:
        print(f"\nOracle told the best m policies, {ALLOCATIONS[allocation]} (mean regret):")
        print(header)
        res = out["oracle"][allocation] = {}
        for m in tops:
            reg = np.array(
                [
                    [
                        oracle_top_m(returns[i], true_mean[i], m, b, args.repeats, rng, allocation)
                        for b in budgets
                    ]
                    for i in range(args.experiments)
                ]
            )
            res[m] = {g: reg[mask].mean(0).tolist() for g, mask in groups.items() if mask.any()}
            for g, row in res[m].items():
                print(f"{f'top {m}, {g}':34s}" + "".join(f"{v:8.3f}" for v in row))
    for path in args.curves:
        saved = json.loads(path.read_text())["regret"]
        print(f"\n{path.name}: mean regret by the kind of best policy")
        print(header)
        for name, s in saved.items():
            if "curves" not in s:
                continue
            c = np.asarray(s["curves"])
            if c.shape[0] != args.experiments:
                raise SystemExit(
                    f"error: --curves {path}: {name!r} has {c.shape[0]} experiments, expected "
                    f"{args.experiments} (the same --experiments, --seed-offset and -K)"
                )
            out["methods"][name] = {}
            for g, mask in groups.items():
                if mask.any():
                    row = c[mask][:, [b - 1 for b in budgets]].mean(0)
                    out["methods"][name][g] = row.tolist()
                    print(f"{f'{name[:20]}, {g}':34s}" + "".join(f"{v:8.3f}" for v in row))
    return out


if __name__ == "__main__":
    main()
