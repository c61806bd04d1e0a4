"""Reproduce the A-OPS paper's cartpole_swingup experiment (its Figure 14) on the released data.

Each experiment samples `K` (50) of the 76 released policies with
`random.seed(805 + i)` / `numpy.random.seed(805 + i)` exactly as the authors'
notebook does (`random.sample` over the policies, then sorted by name); a
rollout of policy k draws one of its 5000 recorded returns at random; the
simple regret after each rollout is `max true mean - true mean of the
recommendation`. Every method sees the same return draws (common random
numbers). Prints mean regret ± standard error at the budgets of the paper's
table for the 8 ablations (GP or Ind x UCB or uniform x with or without OPE)
and OPE alone, A-OPS minus the best other method at each budget paired over
the experiments (the paper's ordering, with its standard error), the median
time of one `observe` + `suggest` step, and saves the curves as JSON and PNG.
With `--released` it also replays the authors' released recipe on the same
experiments (`reference_aops.py`), so the issue's reference can be compared on
any seed set or K, not only the one the authors' numbers come from.

    python benchmarks/paper_cartpole.py                       # the full run, 100 experiments
    python benchmarks/paper_cartpole.py --experiments 10 --steps 25   # a quick look
    python benchmarks/paper_cartpole.py --seed-offset 5000 --experiments 60 --released
    python benchmarks/paper_cartpole.py --workers 1,4,16 --experiments 30   # asynchronous

With `--workers W1,W2,...` it runs A-OPS with W simulated asynchronous workers
instead: episode durations are random (log-normal, `--duration-sigma`, seeded
by the experiment), a worker that finishes has its return observed and gets
its next policy from `suggest(pending=<the policies still running>)`, and the
regret is taken after each finished episode; W=1 is the sequential loop.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: threads only contend
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_aops import ActivePolicySelector

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_experiments import (  # noqa: E402
    BUDGETS,
    REFERENCE,
    add_experiment_arguments,
    experiments,
    load,
    mean_se,
)

AOPS = "A-OPS (GP+UCB+OPE)"
RELEASED = "released recipe (replay)"
METHODS = {
    # name: (model, acquisition, use_ope)
    "A-OPS (GP+UCB+OPE)": ("gp", "ucb", True),
    "GP+Uniform+OPE": ("gp", "uniform", True),
    "Ind+UCB+OPE": ("independent", "ucb", True),
    "Ind+Uniform+OPE": ("independent", "uniform", True),
    "GP+UCB": ("gp", "ucb", False),
    "GP+Uniform": ("gp", "uniform", False),
    "Ind+UCB": ("independent", "ucb", False),
    "Ind+Uniform": ("independent", "uniform", False),
}


def run_method(
    model,
    acquisition,
    use_ope,
    dist,
    ope,
    returns,
    draws,
    true_mean,
    steps,
    seed,
    *,
    rules=None,
    **kw,
):
    """Replay one method; the regret of the posterior mean's arg-max after each step.

    `rules`: an optional `{deploy rule: list}` (`"lcb"`, ...) that gets the regret of
    that rule's pick (:meth:`PolicyPosterior.deploy`) after each step, on the same episodes.
    """  # fmt: skip
    if not use_ope or model != "gp":
        kw = {k: v for k, v in kw.items() if k != "ope_trust"}
    sel = ActivePolicySelector(
        dist, ope=ope if use_ope else None, model=model, acquisition=acquisition, seed=seed, **kw
    )
    used = np.zeros(len(true_mean), dtype=int)
    regrets, times = [], []
    best = true_mean.max()
    k = sel.suggest()
    for _ in range(steps):
        r = float(returns[k, draws[k, used[k]]])
        used[k] += 1
        t0 = time.perf_counter()
        sel.observe(k, r)
        k = sel.suggest()
        times.append(time.perf_counter() - t0)
        regrets.append(best - true_mean[sel.recommend()])
        if rules:
            post = sel.joint_posterior()
            for rule, out in rules.items():
                out.append(best - true_mean[post.deploy(rule)])
    return regrets, times


def run_async(
    dist, ope, returns, draws, true_mean, steps, seed, workers, sigma, **kw
) -> list[float]:
    """A-OPS with `workers` asynchronous workers; the regret after each finished episode."""
    import heapq

    sel = ActivePolicySelector(dist, ope=ope, seed=seed, **kw)
    rng = np.random.default_rng([seed, 7])  # durations: the same for every W at a position
    used = np.zeros(len(true_mean), dtype=int)
    best = true_mean.max()
    running: list[tuple[float, int, int]] = []  # (finish time, start order, policy)
    started = finished = 0
    regrets: list[float] = []

    def start(now: float) -> None:
        nonlocal started
        k = sel.suggest(pending=[p for _, _, p in running])
        heapq.heappush(running, (now + float(rng.lognormal(0.0, sigma)), started, k))
        started += 1

    for _ in range(min(workers, steps)):
        start(0.0)
    while running:
        now, _, k = heapq.heappop(running)
        sel.observe(k, float(returns[k, draws[k, used[k]]]))
        used[k] += 1
        finished += 1
        regrets.append(best - true_mean[sel.recommend()])
        if started < steps:
            start(now)
    return regrets


def async_main(args, ex, kw, gap) -> dict:
    workers = [int(w) for w in args.workers.split(",")]
    curves = {w: [] for w in workers}
    t_start = time.time()
    for i in range(args.experiments):
        for w in workers:
            curves[w].append(
                run_async(
                    ex["distances"][i],
                    ex["ope"][i],
                    ex["returns"][i],
                    ex["draws"][i],
                    ex["true_mean"][i],
                    args.steps,
                    args.seed_offset + i,
                    w,
                    args.duration_sigma,
                    **kw,
                )  # fmt: skip
            )
        if (i + 1) % max(1, args.experiments // 10) == 0:
            print(f"  {i + 1}/{args.experiments} experiments, {time.time() - t_start:.0f} s")
    budgets = [b for b in BUDGETS if b <= args.steps]
    print(
        f"\nA-OPS regret after n finished episodes with W asynchronous workers (mean ± s.e. "
        f"over {args.experiments} experiments, K={args.num_policies}, seeds "
        f"{args.seed_offset}-{args.seed_offset + args.experiments - 1}; durations log-normal, "
        f"sigma {args.duration_sigma}; gap {gap:.2f})"
    )
    print(f"{'workers':<10}" + "".join(f"{b:>14d}" for b in budgets))
    summary, base = {}, None
    for w, c in curves.items():
        mean, se = mean_se(c)
        base = mean if base is None else base
        summary[w] = {"mean": mean.tolist(), "se": se.tolist()}
        print(f"W={w:<8}" + "".join(f"{mean[b - 1]:8.2f} ±{se[b - 1]:4.2f}" for b in budgets))
    print(f"{'':10}" + "".join(f"{'vs W=' + str(workers[0]):>14}" for _ in budgets))
    for w in workers[1:]:
        mean = np.asarray(summary[w]["mean"])
        print(f"W={w:<8}" + "".join(f"{mean[b - 1] - base[b - 1]:+14.2f}" for b in budgets))
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"paper_cartpole_async_K{args.num_policies}_s{args.seed_offset}_n{args.experiments}"
    (args.out / f"{stem}.json").write_text(
        json.dumps(
            {
                "args": {k: str(v) for k, v in vars(args).items()},
                "budgets": budgets,
                "gap": gap,
                "regret": summary,
            },
            indent=1,
        )  # fmt: skip
    )
    print(f"\nSaved {args.out / stem}.json")
    return summary


def paired_against_best_other(curves: dict, budgets: list[int], method=AOPS) -> list[dict]:
    """At each budget, `method` minus the method with the lowest mean regret among the others.

    The paper's ordering is a statement about means over the same experiments (every method
    sees the same return draws), so the paired difference and its standard error say whether
    it holds beyond noise; also the experiments where each missed the best policy.
    """
    if method not in curves or len(curves) < 2:
        return []
    a = np.asarray(curves[method])
    rows = []
    for b in budgets:
        col = {m: np.asarray(c)[:, b - 1] for m, c in curves.items() if m != method}
        other = min(col, key=lambda m: col[m].mean())
        d = a[:, b - 1] - col[other]
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        rows.append(
            {
                "budget": b,
                "against": other,
                "diff": float(d.mean()),
                "se": se,
                "aops_missed": int((a[:, b - 1] > 0).sum()),
                "other_missed": int((col[other] > 0).sum()),
            }
        )
    return rows


def released_rows(args, aops_curves, budgets, summary) -> list[dict]:
    """Replay the released recipe on the same experiments; print and return A-OPS minus it."""
    from reference_aops import run_released

    ex = experiments(load(args.data), args.num_policies, args.seed_offset, args.experiments,
                     args.steps)  # fmt: skip
    reg = run_released(
        ex["distances"], ex["ope"], ex["returns"], ex["draws"], ex["true_mean"], args.steps,
        seed=args.seed_offset, dtype=torch.float32,
    )  # fmt: skip
    mean, se = mean_se(reg)
    summary[RELEASED] = {"mean": mean.tolist(), "se": se.tolist(), "curves": reg.round(4).tolist()}
    print(f"{RELEASED:24s}" + "".join(f"{mean[b - 1]:8.2f} ±{se[b - 1]:4.2f}" for b in budgets))
    a = np.asarray(aops_curves)
    rows = []
    print("\nA-OPS minus the released recipe (replay), paired over the experiments:")
    for b in budgets:
        d = a[:, b - 1] - reg[:, b - 1]
        s = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        rows.append({"budget": b, "diff": float(d.mean()), "se": s})
        print(f"  {b:4d} rollouts: {d.mean():+7.3f} ±{s:6.3f}")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_experiment_arguments(p)
    p.add_argument("--methods", default="all", help="comma-separated method names, or 'all'")
    p.add_argument(
        "--noise", default="pooled", choices=["pooled", "heteroscedastic", "homoscedastic"]
    )
    p.add_argument("--variance-bandwidth", type=float, default=None)
    p.add_argument("--tie-noise", action="store_true")
    p.add_argument(
        "--ope-trust",
        default="shared",
        choices=["shared", "outlier"],
        help="per-policy OPE trust of the GP (the released data has no behaviour actions, so "
        "the support kinds cannot run here)",
    )
    p.add_argument("--prior-mean", default=None, choices=["pessimistic", "constant"])
    p.add_argument("--sqrt-beta", type=float, default=None, help="UCB exploration weight (5)")
    p.add_argument("--refit-max-iter", type=int, default=None)
    p.add_argument("--priors", default=None, help="GPPriors overrides as a Python dict literal")
    p.add_argument(
        "--released",
        action="store_true",
        help="also replay the authors' released A-OPS recipe on the same experiments "
        "(benchmarks/reference_aops.py; about 7.5 min per 100 experiments of 50 policies)",
    )
    p.add_argument(
        "--deploy",
        default="mean",
        help="comma-separated deploy rules read off A-OPS's posterior on the same episodes: "
        "'mean' (the paper's) and 'lcb' (the highest 95%% lower bound); each rule but 'mean' "
        "adds a row 'A-OPS, deploy <rule>'",
    )
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--no-plot", action="store_true")
    p.add_argument(
        "--workers",
        default=None,
        help="comma-separated numbers of asynchronous workers (A-OPS only), e.g. 1,4,16",
    )
    p.add_argument(
        "--duration-sigma", type=float, default=0.5, help="log-normal sigma of episode durations"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    methods = (
        list(METHODS) if args.methods == "all" else [m.strip() for m in args.methods.split(",")]
    )
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(
            f"--methods: unknown {unknown}; expected 'all' or comma-separated names from "
            f"{list(METHODS)} (OPE alone is always reported)"
        )

    if not args.data.exists():
        raise SystemExit(f"error: data file {args.data} not found; pass --data PATH.")
    data = load(args.data)
    all_true = data["returns"].mean(1)
    gap = float(all_true.max() - all_true.min())
    kw = {"noise": args.noise, "tie_noise": args.tie_noise}
    if args.ope_trust != "shared":
        kw["ope_trust"] = args.ope_trust
    if args.variance_bandwidth is not None:
        kw["variance_bandwidth"] = args.variance_bandwidth
    if args.sqrt_beta is not None:
        kw["sqrt_beta"] = args.sqrt_beta
    if args.prior_mean:
        kw["prior_mean"] = args.prior_mean
    if args.priors:
        import ast

        from torchrl_aops import GPPriors

        kw["priors"] = GPPriors(**ast.literal_eval(args.priors))
    if args.refit_max_iter is not None:
        kw["refit_max_iter"] = args.refit_max_iter
    ex = experiments(data, args.num_policies, args.seed_offset, args.experiments, args.steps)
    if args.workers:
        return async_main(args, ex, kw, gap)
    rules = [r.strip() for r in args.deploy.split(",") if r.strip() and r.strip() != "mean"]
    if set(rules) - {"lcb"}:
        p.error(f"--deploy: expected rules from ('mean', 'lcb'), got {args.deploy!r}")
    curves = {m: [] for m in methods}
    curves["OPE alone"] = []
    curves.update({f"A-OPS, deploy {r}": [] for r in rules if AOPS in methods})
    step_times = {m: [] for m in methods}
    t_start = time.time()
    for i in range(args.experiments):
        seed = args.seed_offset + i
        true_mean, ope = ex["true_mean"][i], ex["ope"][i]
        curves["OPE alone"].append(
            [float(true_mean.max() - true_mean[np.argmax(ope)])] * args.steps
        )
        for m in methods:
            model, acquisition, use_ope = METHODS[m]
            extra = {r: [] for r in rules} if m == AOPS else None
            reg, times = run_method(
                model,
                acquisition,
                use_ope,
                ex["distances"][i],
                ope,
                ex["returns"][i],
                ex["draws"][i],
                true_mean,
                args.steps,
                seed,
                rules=extra,
                **kw,
            )
            curves[m].append(reg)
            for r, c in (extra or {}).items():
                curves[f"A-OPS, deploy {r}"].append(c)
            step_times[m].extend(times)
        if (i + 1) % max(1, args.experiments // 10) == 0:
            print(
                f"  {i + 1}/{args.experiments} experiments, {time.time() - t_start:.0f} s",
                flush=True,
            )

    budgets = [b for b in BUDGETS if b <= args.steps]
    summary = {}
    header = f"{'method':24s}" + "".join(f"{b:>14d}" for b in budgets)
    print(
        f"\nSimple regret (mean ± s.e. over {args.experiments} experiments, K={args.num_policies}, "
        f"seeds {args.seed_offset}-{args.seed_offset + args.experiments - 1}; "
        f"best-worst gap {gap:.2f})"
    )
    print(header)
    for m, c in curves.items():
        mean, se = mean_se(c)
        summary[m] = {
            "mean": mean.tolist(),
            "se": se.tolist(),
            "curves": np.asarray(c).round(4).tolist(),  # per experiment, for identification_bound
        }
        print(f"{m:24s}" + "".join(f"{mean[b - 1]:8.2f} ±{se[b - 1]:4.2f}" for b in budgets))
        if m in REFERENCE and args.num_policies == 50 and args.seed_offset == 805:
            ref = REFERENCE[m]
            print(
                f"{'  reference (TF code)':24s}"
                + "".join(f"{ref[BUDGETS.index(b)]:14.2f}" for b in budgets)
            )
    paired = paired_against_best_other(  # the other deploy rules are A-OPS itself, not rivals
        {m: c for m, c in curves.items() if not m.startswith("A-OPS, deploy")}, budgets
    )
    released = []
    if args.released and AOPS in curves:
        released = released_rows(args, curves[AOPS], budgets, summary)
    if paired:
        print(
            "\nA-OPS minus the best other method at each budget, paired over the experiments "
            "(negative: A-OPS ahead; missed: experiments without the best policy)"
        )
        for b, row in zip(budgets, paired, strict=True):
            print(
                f"  {b:4d} rollouts: {row['diff']:+7.3f} ±{row['se']:6.3f} against "
                f"{row['against']} (missed {row['aops_missed']} / {row['other_missed']})"
            )
    print("\nMedian time of one observe + suggest step (one thread):")
    for m, t in step_times.items():
        if t:
            print(f"  {m:24s} {1000 * statistics.median(t):7.2f} ms")
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"paper_cartpole_K{args.num_policies}_s{args.seed_offset}_n{args.experiments}"
    (args.out / f"{stem}.json").write_text(
        json.dumps(
            {
                "args": {k: str(v) for k, v in vars(args).items()},
                "budgets": budgets,
                "gap": gap,
                "regret": summary,
                "paired_against_best_other": paired,
                "paired_against_released": released,
                "median_step_ms": {
                    m: 1000 * statistics.median(t) for m, t in step_times.items() if t
                },
            },
            indent=1,
        )
    )
    if not args.no_plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4.5))
        x = np.arange(1, args.steps + 1)
        for m, s in summary.items():
            mean, se = np.asarray(s["mean"]), np.asarray(s["se"])
            style = "-" if "UCB" in m else ("--" if "Uniform" in m else ":")
            ax.plot(x, mean, style, label=m, lw=1.5 if m.startswith("A-OPS") else 1)
            ax.fill_between(x, mean - se, mean + se, alpha=0.15)
        ax.set_xlabel("online rollouts")
        ax.set_ylabel("simple regret")
        ax.set_title(f"cartpole_swingup, K={args.num_policies}, {args.experiments} experiments")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(args.out / f"{stem}.png", dpi=120)
        print(f"\nSaved {args.out / stem}.json and .png")
    return summary


if __name__ == "__main__":
    main()
