"""Regret of the selector whose hyper-parameter fit reads a subset, against the exact fit.

At K above `fit_policies` the MAP fit reads every policy with returns and a
fixed random subset of the others (the posterior always conditions on every
observation). This runs the same synthetic K-policy problems with
`fit_policies=None` (every policy in every fit, the exact GP) and with each
subset size, and prints the mean regret (and its standard error over
problems) after each budget, and the time per step.

python benchmarks/fit_subset_regret.py -K 1000 --seeds 100-119 --sizes none 500
python benchmarks/fit_subset_regret.py -K 1000 --seeds 100-119 --agreement 500
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import statistics
import time

import numpy as np
import torch

from torchrl_aops import ActivePolicySelector, action_distances
from torchrl_aops.selection.synthetic import make_policy_set


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def run(ps, distances, fit_policies, budgets, seed: int) -> tuple[dict[int, float], float]:
    """Regret after each budget and the mean step time of one selection run."""
    sel = ActivePolicySelector(distances, ope=ps.ope, fit_policies=fit_policies, seed=seed)
    rng = np.random.default_rng(seed)
    best = float(ps.true_values.max())
    out, t0 = {}, time.perf_counter()
    for n in range(1, max(budgets) + 1):
        k = sel.suggest()
        sel.observe(k, ps.rollout(k, rng))
        if n in budgets:
            out[n] = best - float(ps.true_values[sel.recommend()])
    return out, (time.perf_counter() - t0) / max(budgets)


def agreement(ps, distances, history, fit_policies) -> dict[str, float]:
    """Fit from scratch on the same observations, exactly and on the subset; compare.

    Free of the trajectory's chaos (a different first suggestion sends a run of
    200 rollouts elsewhere): the same data, two fits, the two posteriors.
    """
    out = []
    for size in (None, fit_policies):
        sel = ActivePolicySelector(distances, ope=ps.ope, fit_policies=size, seed=0)
        sel.observe_many([k for k, _ in history], [v for _, v in history])
        t0 = time.perf_counter()
        sel.fit()
        mean, std = sel.posterior()
        out.append((sel.recommend(), mean.numpy(), std.numpy(), time.perf_counter() - t0))
    (rec_a, mean_a, std_a, t_a), (rec_b, mean_b, _, t_b) = out
    best = float(ps.true_values.max())
    return {
        "same_recommendation": float(rec_a == rec_b),
        "regret_exact": best - float(ps.true_values[rec_a]),
        "regret_subset": best - float(ps.true_values[rec_b]),
        "max_mean_shift_in_std": float(np.max(np.abs(mean_b - mean_a) / std_a)),
        "fit_s_exact": t_a,
        "fit_s_subset": t_b,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("-K", "--policies", type=int, default=1000)
    p.add_argument("--seeds", default="100-119", help="problem seeds: 'a-b' or 'a,b,c'")
    p.add_argument("--budgets", type=int, nargs="+", default=[50, 200])
    p.add_argument("--sizes", nargs="+", default=["none", "500"], help="fit_policies values")
    p.add_argument("--states", type=int, default=50, help="fingerprint states per policy")
    p.add_argument("--json", default=None, help="write every run's regrets here")
    p.add_argument(
        "--data-from-subset",
        action="store_true",
        help="with --agreement: the observations come from a run with the subset fit (faster "
        "than an exact run; the comparison itself is on the same data either way)",
    )
    p.add_argument(
        "--agreement",
        type=int,
        default=None,
        help="instead: fit from scratch exactly and with this fit_policies on the same "
        "observations (those of an exact run after each budget) and compare",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.agreement is not None:
        rows = {b: [] for b in args.budgets}
        for seed in _seeds(args.seeds):
            ps = make_policy_set(args.policies, num_states=args.states, seed=seed)
            d = action_distances(ps.actions)
            source = args.agreement if args.data_from_subset else None
            sel = ActivePolicySelector(d, ope=ps.ope, fit_policies=source, seed=seed)
            rng = np.random.default_rng(seed)
            for n in range(1, max(args.budgets) + 1):
                k = sel.suggest()
                sel.observe(k, ps.rollout(k, rng))
                if n in args.budgets:
                    rows[n].append(agreement(ps, d, sel.history, args.agreement))
            print(f"seed {seed}: " + "; ".join(f"{b}: {rows[b][-1]}" for b in args.budgets))
        for b in args.budgets:
            r = rows[b]
            mean = {key: statistics.fmean(x[key] for x in r) for key in r[0]}
            diff = [x["regret_subset"] - x["regret_exact"] for x in r]
            se = statistics.stdev(diff) / len(diff) ** 0.5 if len(diff) > 1 else float("nan")
            print(
                f"after {b} returns, fit_policies={args.agreement} against the exact fit "
                f"({len(r)} problems): same recommendation {mean['same_recommendation']:.2f}, "
                f"regret {mean['regret_subset']:.3f} vs {mean['regret_exact']:.3f} "
                f"(difference {statistics.fmean(diff):+.3f} ± {se:.3f}), largest posterior-mean "
                f"shift {mean['max_mean_shift_in_std']:.2f} std (mean over problems), fit "
                f"{mean['fit_s_subset']:.2f} s vs {mean['fit_s_exact']:.2f} s"
            )
        return
    sizes = [None if s.lower() == "none" else int(s) for s in args.sizes]
    regrets = {s: {b: [] for b in args.budgets} for s in sizes}
    times = {s: [] for s in sizes}
    for seed in _seeds(args.seeds):
        ps = make_policy_set(args.policies, num_states=args.states, seed=seed)
        d = action_distances(ps.actions)
        row = []
        for s in sizes:
            r, t = run(ps, d, s, set(args.budgets), seed)
            for b in args.budgets:
                regrets[s][b].append(r[b])
            times[s].append(t)
            row.append(f"{s}: " + " ".join(f"{r[b]:.2f}" for b in args.budgets))
        print(f"seed {seed}: " + "; ".join(row), flush=True)
    for s in sizes:
        cells = []
        for b in args.budgets:
            v = regrets[s][b]
            se = statistics.stdev(v) / len(v) ** 0.5 if len(v) > 1 else float("nan")
            cells.append(f"{b}: {statistics.fmean(v):.3f} ± {se:.3f}")
        print(
            f"fit_policies={s}: regret " + ", ".join(cells) + f"; mean step "
            f"{1000 * statistics.fmean(times[s]):.0f} ms",
            flush=True,
        )
    if None in sizes and len(args.seeds) and len(sizes) > 1:
        for s in sizes:
            if s is None:
                continue
            for b in args.budgets:
                diff = np.subtract(regrets[s][b], regrets[None][b])
                se = diff.std(ddof=1) / len(diff) ** 0.5 if len(diff) > 1 else float("nan")
                gap = statistics.fmean(regrets[None][b])
                print(
                    f"fit_policies={s} - exact at {b}: {diff.mean():+.3f} ± {se:.3f} "
                    f"(exact {gap:.3f})"
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({str(s): {str(b): v for b, v in r.items()} for s, r in regrets.items()}, f)


if __name__ == "__main__":
    main()
