"""Are the numbers a run prints true? P(best), P(epsilon-good), P(value > V), the intervals,
the expected regret and the stop, each claimed against how often it held.

Replays selection from stored returns (so a replay costs selector time only) and, after
every return, reads what the posterior claims and checks it against the true values:

- **P(best)** and **P(epsilon-good)** of the pick (the posterior mean's arg-max): the
  claimed probability, binned, against the share of the picks that were the best, or
  within the tolerance of it;
- **P(value > V)** of every candidate for V at the true values' quartiles: binned against
  the share that were above V (the must-beat gate's claim);
- the **50% and 90% intervals**' coverage of the true values;
- the **expected regret** claimed against the realised regret, by budget;
- the **stop**: with `stop_when_confident=P` and the default tolerance, how often it
  fires within the budget, after how many returns, and how often its pick is within the
  tolerance, beside the return from which the pick stays right; the same for the
  anytime-valid rule (`stop_rule="anytime"`).

Sources of stored returns:

- `released` (default): the A-OPS authors' cartpole_swingup policies (`--experiments`
  subsets of `--num-policies`, seeds from `--seed-offset`: 805-904 chose the defaults;
  5000 on played no part in choosing anything);
- `suite:TASK[,TASK...]`: the suite's zoos (`integrations.zoo.suite`) that are built and
  whose FQE estimates are cached (nothing is built here; `benchmarks/suite.py` builds them).

Run::

    python benchmarks/calibration.py                                  # released, seeds 5000+
    python benchmarks/calibration.py --seed-offset 805 --experiments 60 # the choosing seeds
    python benchmarks/calibration.py --source suite:cartpole_v1,finger_spin --experiments 20
    python benchmarks/calibration.py --option noise=homoscedastic      # another selector
    python benchmarks/calibration.py --plot docs/img/calibration.png
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import ast
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from torchrl_aops import ActivePolicySelector
from torchrl_aops.selection.models.gp import GPPriors

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper_experiments import DEFAULT_DATA, experiments, load  # noqa: E402

BINS = (0.0, 0.05, 0.2, 0.5, 0.8, 0.95, 1.0000001)
QUARTILES = (0.25, 0.5, 0.75)
LEVELS = (0.5, 0.9)
GATE = 0.95  # the gate's confidence (`--must-beat V --confidence 0.95`)
ANYTIME_EVERY = 10  # the anytime rule is read every this many returns (it is O(returns))


@dataclass
class Task:
    """One set of candidates with stored returns: what a replay needs."""

    name: str
    distances: np.ndarray  # (K, K)
    ope: np.ndarray  # (K,) or (M, K)
    returns: np.ndarray  # (K, N) stored episodic returns
    truth: np.ndarray  # (K,) true values
    draws: np.ndarray | None = None  # (K, steps) indices into returns; None: drawn by seed
    support: np.ndarray | None = None


@dataclass
class Claims:
    """Everything claimed after each return of one replay, and what held."""

    pbest: list[float] = field(default_factory=list)  # P(pick is the best)
    best: list[bool] = field(default_factory=list)  # it was
    pgood: list[float] = field(default_factory=list)  # P(regret of pick <= tolerance)
    good: list[bool] = field(default_factory=list)  # it was within the tolerance
    tolerance: list[float] = field(default_factory=list)
    above: list[np.ndarray] = field(default_factory=list)  # (Q, K) claimed P(value > V_q)
    is_above: list[np.ndarray] = field(default_factory=list)  # (Q, K) held
    # the gate's decision (`must_beat(V_q, 0.95)`): (held, candidate had returns) per deploy
    gate: list[tuple[bool, bool]] = field(default_factory=list)
    covered: list[np.ndarray] = field(default_factory=list)  # (L, K) inside the interval
    count: list[np.ndarray] = field(default_factory=list)  # (K,) returns of each so far
    claimed_regret: list[float] = field(default_factory=list)
    regret: list[float] = field(default_factory=list)
    stops: dict = field(default_factory=dict)  # rule -> (step or None, regret, tolerance)


def released_tasks(args) -> list[Task]:
    data = load(args.data)
    ex = experiments(data, args.num_policies, args.seed_offset, args.experiments, args.steps)
    return [
        Task(
            f"released seed {args.seed_offset + i}",
            ex["distances"][i],
            ex["ope"][i],
            ex["returns"][i],
            ex["true_mean"][i],
            _extend(ex["draws"][i], ex["returns"][i].shape[1], args, args.seed_offset + i),
        )
        for i in range(args.experiments)
    ]


def _extend(draws: np.ndarray, n: int, args, seed: int) -> np.ndarray:
    """`draws` (the benchmark's, kept as they are) and more for the anytime rule's longer runs."""
    more = args.anytime_steps - draws.shape[1]
    if more <= 0:
        return draws
    extra = np.random.default_rng(seed + 1_000_000).integers(0, n, size=(draws.shape[0], more))
    return np.concatenate([draws, extra], axis=1)


def suite_tasks(names: list[str], args) -> list[Task]:
    """The built suite zoos among `names`, once per experiment (seeds from --seed-offset)."""
    from offline_zoo import offline_inputs
    from torchrl_aops.integrations.zoo.snapshots import zoo_cache_dir
    from torchrl_aops.integrations.zoo.suite import get_suite_zoo, suite_zoo_dir

    out = []
    for name in names:
        if not (suite_zoo_dir(name, fast=args.fast) / "zoo.json").is_file():
            print(f"  {name}: no built zoo, skipped (benchmarks/suite.py --tasks {name} builds it)")
            continue
        zoo = get_suite_zoo(name, seed=0, fast=args.fast, log=lambda *a: None)
        fqe_kwargs = {"num_steps": args.fqe_steps} if args.fqe_steps else {}
        inputs = offline_inputs(zoo, zoo_cache_dir() / "fqe", fqe_kwargs=fqe_kwargs, log=print)
        truth = zoo.true_values.numpy()
        returns = zoo.episode_returns.numpy()
        for e in range(args.experiments):
            rng = np.random.default_rng(args.seed_offset + e)
            draws = rng.integers(0, returns.shape[1], size=(len(truth), args.steps))
            out.append(
                Task(f"{name} seed {args.seed_offset + e}", np.asarray(inputs["distances"]),
                     np.asarray(inputs["fqe"]), returns, truth,
                     _extend(draws, returns.shape[1], args, args.seed_offset + e))
            )  # fmt: skip
    return out


def replay(
    task: Task,
    steps: int,
    seed: int,
    *,
    stop: float,
    options: dict,
    anytime_steps: int = 0,
    tolerance: float | None = None,
    tolerance_share: float | None = None,
) -> Claims:
    """One run of the selector on `task`; the claims after each return and the stops.

    Every claim is the selector's own (`probability_best_and_regret`, `probability_good`,
    `tolerance`, `stop_reason`, `joint_posterior`), as a run prints them. The anytime
    rule is read with the stored returns' range as `return_bounds`; with `anytime_steps`
    beyond `steps` the run goes on (reading only that rule) to see when it fires.
    """
    sel = ActivePolicySelector(task.distances, ope=task.ope, seed=seed, **options)
    truth = task.truth
    best = float(truth.max())
    quart = np.quantile(truth, QUARTILES)
    bounds = (float(task.returns.min()), float(task.returns.max()))
    z = {level: float(torch.special.ndtri(torch.tensor(0.5 + level / 2))) for level in LEVELS}
    used = np.zeros(len(truth), dtype=int)
    claims = Claims()
    for step in range(1, max(steps, anytime_steps) + 1):
        k = sel.suggest()
        r = float(task.returns[k, task.draws[k, used[k]]])
        used[k] += 1
        sel.observe(k, r)
        post = sel.joint_posterior()
        mean, std = post.mean.numpy(), post.std.numpy()
        pick = int(np.argmax(mean))
        regret = best - float(truth[pick])
        if tolerance_share is not None:  # another share of the spread than the default's
            tolerance = tolerance_share * float(mean.max() - mean.min())
        tol = sel.tolerance() if tolerance is None else tolerance
        if step <= anytime_steps and "anytime" not in claims.stops and step % ANYTIME_EVERY == 0:
            reason = sel.stop_reason(
                stop, tolerance=tolerance, stop_rule="anytime", return_bounds=bounds
            )
            if reason == "confident":
                claims.stops["anytime"] = (step, regret, tol)
        if step > steps:
            if "anytime" in claims.stops:
                break
            continue
        pbest, claimed_regret = sel.probability_best_and_regret()
        claims.pbest.append(float(pbest[pick]))
        claims.best.append(regret <= 0.0)
        claims.pgood.append(sel.probability_good(tolerance))
        claims.good.append(regret <= tol)
        claims.tolerance.append(tol)
        claims.above.append(np.stack([post.probability_above(float(v)).numpy() for v in quart]))
        claims.is_above.append(truth[None, :] > quart[:, None])
        for v in quart:  # what a CI gate deploys: the mean rule among those that clear V
            chosen = post.pick("mean", must_beat=float(v), confidence=GATE)
            if chosen is not None:
                claims.gate.append((bool(truth[chosen] > v), bool(used[chosen] > 0)))
        claims.covered.append(np.stack([np.abs(truth - mean) <= z[lv] * std for lv in LEVELS]))
        claims.count.append(used.copy())
        claims.claimed_regret.append(claimed_regret)
        claims.regret.append(regret)
        if (
            "bayes" not in claims.stops
            and sel.stop_reason(stop, tolerance=tolerance) == "confident"
        ):
            claims.stops["bayes"] = (step, regret, tol)
    return claims


def binned(claimed: np.ndarray, held: np.ndarray) -> list[tuple[str, int, float, float]]:
    """`(bin, count, mean claim, share held)` per bin of claimed probability."""
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        sel = (claimed >= lo) & (claimed < hi)
        if sel.any():
            rows.append((f"{lo:.2f}-{min(hi, 1):.2f}", int(sel.sum()), float(claimed[sel].mean()),
                         float(held[sel].mean())))  # fmt: skip
    return rows


def summarise(runs: list[Claims], steps: int, stop: float) -> dict:
    """The reliability tables, coverage, regret ratio by budget and the stops of `runs`."""
    cat = lambda name: np.concatenate([np.asarray(getattr(c, name)).ravel() for c in runs])  # noqa: E731
    out: dict = {
        "pbest": binned(cat("pbest"), cat("best")),
        "pgood": binned(cat("pgood"), cat("good")),
        "above": binned(cat("above"), cat("is_above")),
    }
    cov = np.stack([np.stack(c.covered) for c in runs])  # (runs, steps, L, K)
    out["coverage"] = {str(lv): float(cov[:, :, i].mean()) for i, lv in enumerate(LEVELS)}
    count = np.stack([np.stack(c.count) for c in runs])  # (runs, steps, K)
    out["coverage_by_returns"] = {
        name: float(cov[:, :, 1][sel].mean()) if sel.any() else float("nan")
        for name, sel in (("0", count == 0), ("1-2", (count >= 1) & (count <= 2)),
                          ("3+", count >= 3))
    }  # fmt: skip
    above, held = cat("above"), cat("is_above")
    hi = above >= 0.95
    out["gate_095"] = (int(hi.sum()), float(held[hi].mean()) if hi.any() else float("nan"))
    gate = np.array([g for c in runs for g in c.gate], dtype=bool).reshape(-1, 2)
    deployed = {
        "all": gate[:, 0],
        "with returns": gate[gate[:, 1], 0],
        "without": gate[~gate[:, 1], 0],
    }
    out["gate_decisions"] = {
        k: (int(v.size), float(v.mean()) if v.size else float("nan")) for k, v in deployed.items()
    }
    budgets = [b for b in (1, 5, 10, 25, 50, 100, 200) if b <= steps]
    claimed = np.array([c.claimed_regret for c in runs])
    real = np.array([c.regret for c in runs])
    out["regret"] = {
        b: (float(claimed[:, b - 1].mean()), float(real[:, b - 1].mean()),
            float(real[:, b - 1].std(ddof=1) / np.sqrt(len(runs))) if len(runs) > 1 else 0.0)
        for b in budgets
    }  # fmt: skip
    right_from = []
    for c in runs:
        wrong = [i for i, b in enumerate(c.best) if not b]
        right_from.append(None if c.best[-1] is False else (wrong[-1] + 2 if wrong else 1))
    settled = [r for r in right_from if r is not None]
    out["right_from"] = (len(settled), float(np.median(settled)) if settled else float("nan"))
    out["stops"] = {}
    for rule in ("bayes", "anytime"):
        fired = [c.stops[rule] for c in runs if rule in c.stops]
        within = [reg <= tol for _, reg, tol in fired]
        out["stops"][rule] = {
            "fired": len(fired),
            "runs": len(runs),
            "median_step": float(np.median([s for s, _, _ in fired])) if fired else float("nan"),
            "within_tolerance": float(np.mean(within)) if fired else float("nan"),
            "best": float(np.mean([reg <= 0 for _, reg, _ in fired])) if fired else float("nan"),
            "mean_regret": float(np.mean([reg for _, reg, _ in fired])) if fired else float("nan"),
            "mean_tolerance": float(np.mean([t for _, _, t in fired])) if fired else float("nan"),
        }
    return out


def print_summary(label: str, s: dict, stop: float) -> None:
    print(f"\n== {label}")
    for key, title in (("pbest", "P(best) of the pick"), ("pgood", "P(epsilon-good) of the pick"),
                       ("above", "P(value > V), V at the true quartiles")):  # fmt: skip
        print(f"{title}: bin, cases, mean claim, share that held")
        for b, n, c, h in s[key]:
            flag = "  <-- off by more than 0.08" if n >= 100 and abs(c - h) > 0.08 else ""
            print(f"  {b:>11} {n:7d} {c:6.3f} {h:6.3f}{flag}")
    n, held = s["gate_095"]
    print(f"gate: claims P(value > V) >= 0.95: {n} cases, {held:.3f} held (bar 0.93)")
    decisions = ", ".join(
        f"{k} {share:.3f} ({m} cases)" for k, (m, share) in s["gate_decisions"].items()
    )
    print(f"  what the gate deploys (--must-beat V --confidence 0.95) is above V: {decisions}")
    cov = ", ".join(f"{float(k):.0%} intervals cover {v:.3f}" for k, v in s["coverage"].items())
    print(cov + " (bar for 90%: 0.85-0.95)")
    print("  90% coverage by the candidate's returns so far: " + ", ".join(
        f"{k}: {v:.3f}" for k, v in s["coverage_by_returns"].items()))  # fmt: skip
    print("expected regret claimed / realised (mean realised ± s.e.) by budget:")
    for b, (c, r, se) in s["regret"].items():
        ratio = c / r if r > 0 else float("inf")
        print(f"  {b:4d}: claimed {c:7.3f}  realised {r:7.3f} ± {se:.3f}  ratio {ratio:5.2f}")
    settled, med = s["right_from"]
    print(f"the pick stays the best from return {med:.0f} (median) in {settled} runs")
    for rule, st in s["stops"].items():
        print(
            f"stop ({rule}, P >= {stop}): fired in {st['fired']}/{st['runs']} runs, median at "
            f"return {st['median_step']:.0f}; its pick within the tolerance "
            f"{st['within_tolerance']:.3f}, the best {st['best']:.3f}; mean regret "
            f"{st['mean_regret']:.3f} (mean tolerance {st['mean_tolerance']:.3f})"
        )


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (("pbest", "P(best)"), ("pgood", "P(epsilon-good)"), ("above", "P(value > V)"))
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (key, title) in zip(axes, keys, strict=True):
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
        for label, s in results.items():
            rows = s[key]
            ax.plot([r[2] for r in rows], [r[3] for r in rows], marker="o", label=label)
        ax.set(title=title, xlabel="claimed", ylabel="held", xlim=(0, 1), ylim=(0, 1))
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"saved {path}")


def parse_options(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return out


def main(argv=None) -> dict:
    torch.set_num_threads(1)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--source", default="released", help="released, or suite:TASK[,TASK...]")
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--experiments", type=int, default=100)
    p.add_argument("--seed-offset", type=int, default=5000)
    p.add_argument("--num-policies", type=int, default=50)
    p.add_argument("--steps", type=int, default=100, help="returns per replay")
    p.add_argument("--stop", type=float, default=0.95, help="stop_when_confident")
    p.add_argument(
        "--anytime-steps",
        type=int,
        default=0,
        help="read the anytime rule up to this many returns (0: not at all)",
    )
    p.add_argument(
        "--tolerance", type=float, default=None, help="the stop's tolerance (default: the rule)"
    )
    p.add_argument(
        "--tolerance-share",
        type=float,
        default=None,
        help="the stop's tolerance as this share of the spread of the posterior means",
    )
    p.add_argument("--option", action="append", default=[], help="a SelectorConfig field=value")
    p.add_argument("--fast", action="store_true", help="suite: the tiny zoos (a smoke test)")
    p.add_argument("--fqe-steps", type=int, default=None, help="suite: FQE's num_steps")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = p.parse_args(argv)
    options = parse_options(args.option)
    if isinstance(options.get("priors"), dict):
        options["priors"] = GPPriors.from_dict({**GPPriors().to_dict(), **options["priors"]})
    if args.source == "released":
        groups = {"released": released_tasks(args)}
    elif args.source.startswith("suite:"):
        names = [n.strip() for n in args.source[len("suite:") :].split(",") if n.strip()]
        tasks = suite_tasks(names, args)
        groups = {}
        for t in tasks:
            groups.setdefault(t.name.split(" seed ")[0], []).append(t)
    else:
        raise SystemExit(f"--source: expected 'released' or 'suite:TASK,...', got {args.source!r}")
    results = {}
    for label, tasks in groups.items():
        t0 = time.perf_counter()
        runs = [
            replay(t, args.steps, args.seed_offset + i, stop=args.stop,
                   options=options, anytime_steps=args.anytime_steps, tolerance=args.tolerance,
                   tolerance_share=args.tolerance_share)
            for i, t in enumerate(tasks)
        ]  # fmt: skip
        s = summarise(runs, args.steps, args.stop)
        results[label] = s
        print_summary(f"{label}: {len(runs)} runs of {args.steps} returns, seeds "
                      f"{args.seed_offset}-{args.seed_offset + len(runs) - 1}, options {options} "
                      f"({time.perf_counter() - t0:.0f} s)", s, args.stop)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"calibration_{args.source.replace(':', '_').replace(',', '+')}_s{args.seed_offset}"
    stem += "" if args.tolerance is None else f"_tol{args.tolerance:g}"
    stem += "" if args.tolerance_share is None else f"_share{args.tolerance_share:g}"
    (args.out / f"{stem}_n{args.experiments}.json").write_text(
        json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "results": results},
            indent=1,
            default=str,
        )  # fmt: skip
    )
    if args.plot:
        plot(results, args.plot)
    return results


if __name__ == "__main__":
    main()
