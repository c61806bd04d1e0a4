"""The paper's main figure on a suite of tasks: normalised regret against online episodes.

For every task of the suite (:mod:`torchrl_aops.integrations.zoo.suite`: the
cartpole swingup offline zoo and the suite's offline-trained zoos) this

1. builds or loads the task's zoo (cached under the zoo cache; its build time,
   phase by phase, is printed from ``zoo.json``);
2. runs FQE once on the zoo's dataset and fingerprints the candidates (cached
   beside the zoos, ``$TORCHRL_AOPS_CACHE/zoo/fqe``; ``offline_zoo.offline_inputs``);
3. prints the zoo's hardness (the gap, the candidates within 10% of it, one
   episode's spread against it) and the OPE quality in DOPE's terms
   (Spearman, regret@1, regret@5, absolute error normalised by the gap), and
   whether the zoo is **rejected**: *easy* when a uniform budget of K
   episodes already finds the best (mean regret below 1% of the gap), *noisy*
   when an oracle told the best two candidates (sequential halving,
   ``identification_bound.oracle_top_m``) cannot beat uniform at 4K episodes;
4. replays selection from the stored paired returns (experiment ``i``, seed
   ``--seed-offset + i``, draws the j-th episode of candidate k from its
   returns, the same draws for every method): A-OPS with the default trust
   model and with each other one, the paper's ablations (GP+Uniform+OPE,
   Ind+UCB+OPE, Ind+Uniform+OPE; ``paper_cartpole.run_method``), uniform
   allocation without a model and OPE alone, at every budget 1..4K;
5. prints a table per task and the mean over the accepted held-out tasks (and
   over all accepted tasks) of the gap-normalised regret with standard
   errors, and draws the figure (one panel per task plus the mean);
6. prints what the episodes alone allow on each task (an oracle told the best
   2, 4 or 8 candidates, and sequential halving told nothing), the bound the
   issue's bar is read against, and which rows pass every test of the bar.

The choosing set (where defaults may be chosen) is ``CHOOSING_SET``; every
other task is held out (``HELD_OUT``), see docs/benchmarks.md#suite.

Run::

    python benchmarks/suite.py                              # every task, 20 seeds
    python benchmarks/suite.py --tasks cartpole_v1,walker_stand --experiments 30
    python benchmarks/suite.py --cached-only                # the zoos built so far
    python benchmarks/suite.py --fast --fqe-steps 50 --experiments 2   # smoke test
    python benchmarks/suite.py --fqe-option "hidden_sizes=[64, 64]" --fqe-option tau=0.4  # FQE opts
    python benchmarks/suite.py --merge a/suite_s0_n20.json b/suite_s0_n20.json  # runs apart
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from identification_bound import oracle_top_m  # noqa: E402
from offline_zoo import (  # noqa: E402
    hardness,
    model_inputs,
    offline_inputs,
    spearman,
    uniform_curve,
)
from paper_cartpole import METHODS, run_method  # noqa: E402
from paper_experiments import mean_se  # noqa: E402

from torchrl_aops.selection.models.trust import TRUST_NAMES  # noqa: E402

DEFAULT = "A-OPS (GP+UCB+OPE)"
# The default's run, deployed by the highest lower confidence bound (`--deploy lcb`).
LCB = "A-OPS, deploy lcb"
# `--trust-feature` of the run -> the input that holds it: `excess` (FQE's value above the
# data's best discounted episode return, the run's default) and `action` (the action distance
# from the data).
SUPPORT_FEATURES = {"excess": "excess", "action": "support"}
ABLATIONS = ("GP+Uniform+OPE", "Ind+UCB+OPE", "Ind+Uniform+OPE")
SHOWN = (DEFAULT, "OPE alone", "uniform")


def ope_quality(truth: np.ndarray, ope: np.ndarray) -> dict[str, float]:
    """DOPE's OPE metrics: Spearman, regret@1 and @5 (normalised by the gap), and the mean
    absolute error normalised by the gap.

    Examples:
        >>> q = ope_quality(np.array([0.0, 1.0, 2.0]), np.array([0.0, 2.0, 1.0]))
        >>> q["spearman"], q["regret@1"], q["regret@5"], round(q["abs_error"], 3)
        (0.5, 0.5, 0.0, 0.333)
    """
    gap = float(truth.max() - truth.min()) or 1.0
    order = np.argsort(-ope, kind="stable")
    return {
        "spearman": spearman(ope, truth) if np.ptp(truth) and np.ptp(ope) else float("nan"),
        "regret@1": float((truth.max() - truth[order[0]]) / gap),
        "regret@5": float((truth.max() - truth[order[:5]].max()) / gap),
        "abs_error": float(np.abs(ope - truth).mean() / gap),
    }


def fqe_options(items: list[str]) -> dict:
    """`--fqe-option KEY=VALUE` items as FQE keyword arguments (`FQEConfig.from_options`:
    refused here, not after the zoos are loaded), those that differ from FQE's defaults.

    Examples:
        >>> fqe_options(["hidden_sizes=[64, 64]", "num_steps=3000", "tau=0.4"])
        {'num_steps': 3000, 'hidden_sizes': [64, 64], 'tau': 0.4}
    """
    from torchrl_aops.offline.fqe import FQEConfig

    try:
        config = FQEConfig.from_options(items)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"--fqe-option: {err}") from None
    return config.to_dict(changed_only=True)


def methods() -> dict[str, tuple[str, str, bool, dict]]:
    """label -> (model, acquisition, use OPE, selector options): A-OPS with each trust model
    (the default first), then the paper's ablations."""
    out = {DEFAULT: (*METHODS[DEFAULT], {})}
    # The return-noise model: the default pools each candidate's scatter with its neighbours'
    # (chosen on the released data); the paper's single fitted noise (`--return-noise`).
    out["A-OPS (noise homoscedastic)"] = (*METHODS[DEFAULT], {"noise": "homoscedastic"})
    for trust in TRUST_NAMES:
        if trust == "shared":  # the selector's default
            continue
        if "support" not in trust:
            out[f"A-OPS (trust {trust})"] = (*METHODS[DEFAULT], {"ope_trust": trust})
            continue
        for feature in SUPPORT_FEATURES:  # what `--trust-feature` offers the run
            label = trust.replace("support", f"support[{feature}]")
            out[f"A-OPS (trust {label})"] = (
                *METHODS[DEFAULT],
                {"ope_trust": trust, "feature": feature},
            )
    for name in ABLATIONS:
        out[name] = (*METHODS[name], {})
    return out


def replay(
    truth, returns, inputs, *, experiments: int, seed_offset: int, budget: int, sources=("fqe",)
) -> dict:
    """Normalised regret `(experiments, budget)` of every method on one zoo, budgets 1..budget.

    Experiment `i` draws (seed `seed_offset + i`) which stored episode each rollout returns,
    the same draws for every method (common random numbers).
    """
    k = len(truth)
    gap_ok = truth.max() > truth.min()
    gap = float(truth.max() - truth.min()) if gap_ok else 1.0  # no gap: every regret is 0
    ope = inputs["fqe"]
    budgets = list(range(1, budget + 1))
    fused = np.stack([inputs[name] for name in sources]) if len(sources) > 1 else None
    curves: dict[str, list] = {"OPE alone": [], "uniform": [], **{m: [] for m in methods()}}
    curves[LCB] = []
    extra: dict[str, str | np.ndarray] = {f"OPE alone ({n})": n for n in sources if n != "fqe"}
    # A-OPS with another source as its only OPE (e.g. the model-based estimate alone).
    extra |= {f"A-OPS ({n})": np.asarray(inputs[n]) for n in sources if n != "fqe"}
    if fused is not None:
        extra[f"A-OPS ({'+'.join(sources)})"] = fused
    curves.update({m: [] for m in extra})
    for e in range(experiments):
        seed = seed_offset + e
        rng = np.random.default_rng(seed)
        draws = rng.integers(0, returns.shape[1], size=(k, budget))
        order = rng.permutation(k)
        curves["OPE alone"].append([(truth.max() - truth[int(np.argmax(ope))]) / gap] * budget)
        uniform = uniform_curve(returns, draws, order, truth, budgets) if gap_ok else [0.0] * budget
        curves["uniform"].append(uniform)
        for m, (model, acquisition, use_ope, kw) in methods().items():
            if "feature" in kw:
                kw = dict(kw)
                kw["ope_support"] = inputs[SUPPORT_FEATURES[kw.pop("feature")]]
            rules = {"lcb": []} if m == DEFAULT else None  # read off the same posteriors
            reg, _ = run_method(model, acquisition, use_ope, inputs["distances"], ope, returns,
                                draws, truth, budget, seed, rules=rules, **kw)  # fmt: skip
            curves[m].append((np.asarray(reg) / gap).tolist())
            if rules:
                curves[LCB].append((np.asarray(rules["lcb"]) / gap).tolist())
        for m, what in extra.items():
            if isinstance(what, str):  # another source's arg-max
                pick = int(np.argmax(inputs[what]))
                curves[m].append([(truth.max() - truth[pick]) / gap] * budget)
                continue
            reg, _ = run_method(*METHODS[DEFAULT][:3], inputs["distances"], what, returns, draws,
                                truth, budget, seed)  # fmt: skip
            curves[m].append((np.asarray(reg) / gap).tolist())
    return curves


def verdict(truth, returns, curves, k: int, seed: int) -> str:
    """``"accepted"``, or why the zoo is rejected (``"no gap"``, ``"easy"``, ``"noisy"``)."""
    gap = float(truth.max() - truth.min())
    if gap <= 0:
        return "no gap"
    uni_mean, uni_se = mean_se(curves["uniform"])
    if uni_mean[k - 1] < 0.01:
        return "easy: a uniform budget of K episodes finds the best"
    oracle = oracle_top_m(returns, truth, 2, 4 * k, 2000, np.random.default_rng(seed), "halving")
    beaten = uni_mean[4 * k - 1] - uni_se[4 * k - 1]
    if uni_mean[4 * k - 1] > 0.01 and oracle / gap >= beaten:
        return (
            f"noisy: an oracle told the best two reaches {oracle / gap:.3f} at 4K, uniform "
            f"{uni_mean[4 * k - 1]:.3f}"
        )
    return "accepted"


def run_task(name: str, args) -> dict:
    """Zoo, FQE, hardness, OPE quality, replay and verdict of one task (printed as it goes)."""
    from torchrl_aops.integrations.zoo.snapshots import zoo_cache_dir
    from torchrl_aops.integrations.zoo.suite import HELD_OUT, get_suite_zoo

    t = time.perf_counter()
    zoo = get_suite_zoo(name, seed=args.zoo_seed, fast=args.fast, log=print)
    timings = zoo.info.get("timings", {})
    print(f"\n== {name} ({'held out' if name in HELD_OUT else 'choosing set'}): zoo {zoo.path}")
    print("build time " + ", ".join(f"{k} {v:.0f}s" for k, v in timings.items())
          + f" (loaded in {time.perf_counter() - t:.1f}s)")  # fmt: skip
    fqe_kwargs = fqe_options(args.fqe_option)
    if args.fqe_steps:
        fqe_kwargs["num_steps"] = args.fqe_steps
    t = time.perf_counter()
    inputs = offline_inputs(zoo, zoo_cache_dir() / "fqe", fqe_kwargs=fqe_kwargs)
    print(f"FQE and fingerprints (cached) in {time.perf_counter() - t:.1f}s")
    from torchrl_aops.offline.support import value_excess

    inputs["excess"] = value_excess(inputs["fqe"], zoo.dataset, gamma=zoo.gamma).numpy()
    sources = tuple(x.strip() for x in args.ope.split(",") if x.strip())
    if "model" in sources:
        t = time.perf_counter()
        inputs |= model_inputs(zoo, zoo_cache_dir() / "fqe", steps=args.model_steps)
        print(f"model-based OPE (cached) in {time.perf_counter() - t:.1f}s")
    truth = zoo.true_values.numpy()
    returns = zoo.episode_returns.numpy()
    k = len(truth)
    h = hardness(truth, inputs["fqe"], returns)
    q = ope_quality(truth, inputs["fqe"])
    t = time.perf_counter()
    curves = replay(truth, returns, inputs, experiments=args.experiments,
                    seed_offset=args.seed_offset, budget=4 * k, sources=sources)  # fmt: skip
    status = verdict(truth, returns, curves, k, args.seed_offset)
    sd, top = h.get("return_sd_median", 0.0), h.get("return_sd_top3", 0.0)
    spread = (f"one episode's sd {sd:.2f} (median; {sd / (h['gap'] or 1):.2f} of the gap), "
              f"{top / (h['gap'] or 1):.2f} of the gap for the best three; best - second "
              f"{h.get('best_minus_second_z', float('nan')):.1f} paired s.e. from 0")  # fmt: skip
    dope = ", ".join(f"{m} {v:.3f}" for m, v in q.items())
    print(
        f"K={k}, {len(zoo.dataset)} transitions; gap {h['gap']:.2f}, {h['within_10pct']} within "
        f"10% of it, best - second {h.get('best_minus_second', 0):.2f}, {spread}; FQE {dope}; "
        + status
    )
    quality = {"fqe": q}
    if "model" in sources:
        quality["model"] = ope_quality(truth, inputs["model"])
        model_s, fqe_s = (float(inputs.get(f"{n}_seconds", np.nan)) for n in ("model", "fqe"))
        said = ", ".join(f"{m} {v:.3f}" for m, v in quality["model"].items())
        print(f"model-based OPE: {said} ({model_s:.0f}s when fitted, FQE {fqe_s:.0f}s)")
    print_table(curves, k, f"replayed in {time.perf_counter() - t:.0f}s")
    summary = {m: dict(zip(("mean", "se"), (v.tolist() for v in mean_se(c)), strict=True))
               for m, c in curves.items()}  # fmt: skip
    return {"K": k, "hardness": h, "ope": q, "ope_sources": quality, "status": status,
            "held_out": name in HELD_OUT, "fast": bool(args.fast),
            "timings": timings, "regret": summary}  # fmt: skip


def table_budgets(k: int) -> list[int]:
    return sorted({1, 2, max(1, k // 2), k, 2 * k, 4 * k})


def print_table(curves: dict, k: int, note: str) -> None:
    budgets = table_budgets(k)
    n = len(next(iter(curves.values())))
    print(f"normalised regret (mean ± s.e. over {n} seeds; {note}), budget in episodes:")
    print(f"{'method':28s}" + "".join(f"{b:>15d}" for b in budgets))
    for m, c in curves.items():
        mean, se = mean_se(c)
        print(f"{m:28s}" + "".join(f"{mean[b - 1]:8.3f} ±{se[b - 1]:5.3f}" for b in budgets))


def across_tasks(results: dict, held_out_only: bool) -> dict:
    """Mean over accepted tasks of each method's normalised regret at budgets expressed in
    multiples of K (1, 2 episodes, K/2, K, 2K, 4K), with the standard error of that mean
    (the tasks' standard errors combined)."""
    tasks = [t for t, r in results.items() if r["status"] == "accepted"
             and (r["held_out"] or not held_out_only)]  # fmt: skip
    if not tasks:
        return {}
    out = {"tasks": tasks, "budgets": ["1", "2", "K/2", "K", "2K", "4K"], "regret": {}}
    for m in results[tasks[0]]["regret"]:
        if any(m not in results[t]["regret"] for t in tasks):  # merged runs of other methods
            continue
        rows, ses = [], []
        for t in tasks:
            k = results[t]["K"]
            idx = [0, 1, max(1, k // 2) - 1, k - 1, 2 * k - 1, 4 * k - 1]
            rows.append(np.asarray(results[t]["regret"][m]["mean"])[idx])
            ses.append(np.asarray(results[t]["regret"][m]["se"])[idx])
        mean = np.mean(rows, 0)
        se = np.sqrt(np.sum(np.square(ses), 0)) / len(tasks)
        out["regret"][m] = {"mean": mean.tolist(), "se": se.tolist()}
    return out


def print_across(mean: dict, label: str) -> None:
    if not mean:
        print(f"\n{label}: no accepted task")
        return
    print(f"\n{label} ({', '.join(mean['tasks'])}), normalised regret, mean ± s.e.:")
    print(f"{'method':28s}" + "".join(f"{b:>15s}" for b in mean["budgets"]))
    for m, r in mean["regret"].items():
        print(f"{m:28s}" + "".join(f"{a:8.3f} ±{s:5.3f}"
                                   for a, s in zip(r["mean"], r["se"], strict=True)))  # fmt: skip


def criteria(mean: dict, method: str = DEFAULT) -> list[str]:
    """The issue's bar on the held-out mean, one line per test: `method` (the default A-OPS)
    below OPE alone from 2 episodes and below uniform from K/2 to 4K, each by more than one
    standard error, and at 4K at most half of uniform's regret."""
    if not mean:
        return []
    r = mean["regret"]
    a, a_se = np.asarray(r[method]["mean"]), np.asarray(r[method]["se"])
    lines = []
    for other, start in (("OPE alone", 1), ("uniform", 2)):
        o, o_se = np.asarray(r[other]["mean"]), np.asarray(r[other]["se"])
        for j in range(start, len(a)):
            ok = a[j] + a_se[j] < o[j] - o_se[j]
            said = f"{method} {a[j]:.3f} ± {a_se[j]:.3f} below {other} {o[j]:.3f} ± {o_se[j]:.3f}"
            lines.append(f"{'holds' if ok else 'FAILS'}: {said} at {mean['budgets'][j]}")
    half = a[-1] <= 0.5 * np.asarray(r["uniform"]["mean"])[-1]
    lines.append(f"{'holds' if half else 'FAILS'}: {method} at 4K at most half of uniform's")
    return lines


def rows_meeting_the_bar(mean: dict) -> list[str]:
    """The rows (of every A-OPS variant and ablation) that pass every test of :func:`criteria`."""
    if not mean:
        return []
    rows = [m for m in mean["regret"] if m not in ("OPE alone", "uniform")]
    return [m for m in rows if not any(x.startswith("FAILS") for x in criteria(mean, m))]


# How many of the best candidates the oracle of `identification_bounds` is told.
BOUND_TOPS = (2, 4, 8)
TOLD_NOTHING = "halving, told nothing"


def identification_bounds(results: dict, fast: bool, zoo_seed: int, seed: int,
                          repeats: int = 2000) -> dict:  # fmt: skip
    """What the episodes alone allow, per accepted task with a built zoo, at K/2, K, 2K, 4K
    (gap-normalised regret): an oracle told the best `m` candidates (`BOUND_TOPS`), spending the
    budget on them by sequential halving (``identification_bound.oracle_top_m``), and sequential
    halving over all K told nothing (a best-arm identification with no OPE)."""
    from torchrl_aops.integrations.zoo.suite import get_suite_zoo, suite_zoo_dir

    out = {}
    for name, r in results.items():
        tiny = r.get("fast", fast)  # merged results say which build they replayed
        if r["status"] != "accepted" or not (suite_zoo_dir(name, fast=tiny) / "zoo.json").is_file():
            continue
        zoo = get_suite_zoo(name, seed=zoo_seed, fast=tiny, log=lambda *a: None)
        truth, returns = zoo.true_values.numpy(), zoo.episode_returns.numpy()
        k, gap = len(truth), float(truth.max() - truth.min())
        if k != r["K"]:  # merged results of another build (`--fast` or not)
            continue
        budgets = [max(1, k // 2), k, 2 * k, 4 * k]
        told = {f"oracle told the best {m}": m for m in BOUND_TOPS if m < k} | {TOLD_NOTHING: k}
        out[name] = {
            label: [
                oracle_top_m(returns, truth, m, b, repeats, np.random.default_rng(seed), "halving")
                / gap
                for b in budgets
            ]  # fmt: skip
            for label, m in told.items()
        }
    return out


def print_bounds(bounds: dict, held: dict) -> dict:
    """The bounds per task and their mean over the held-out tasks, beside uniform and the
    default A-OPS; returns that mean (label -> the four budgets)."""
    if not bounds:
        return {}
    print("\nWhat the episodes alone allow (sequential halving; gap-normalised regret at K/2, K, "
          "2K, 4K):")  # fmt: skip
    for name, rows in bounds.items():
        for label, row in rows.items():
            print(f"{name:18s} {label:26s}" + "".join(f"{v:8.3f}" for v in row))
    tasks = [t for t in (held or {}).get("tasks", []) if t in bounds]
    if len(tasks) != len((held or {}).get("tasks", [])) or not tasks:
        return {}
    labels = [lab for lab in bounds[tasks[0]] if all(lab in bounds[t] for t in tasks)]
    mean = {lab: np.mean([bounds[t][lab] for t in tasks], 0).tolist() for lab in labels}
    print(f"Mean over the held-out tasks ({', '.join(tasks)}):")
    for label, row in mean.items():
        print(f"{'':18s} {label:26s}" + "".join(f"{v:8.3f}" for v in row))
    for m in ("uniform", DEFAULT):
        row = np.asarray(held["regret"][m]["mean"])[2:]
        print(f"{'':18s} {m[:26]:26s}" + "".join(f"{v:8.3f}" for v in row))
    half = 0.5 * held["regret"]["uniform"]["mean"][-1]
    print(f"the bar at 4K (half of uniform's): {half:.3f}")
    return mean


def plot(results: dict, mean: dict, path: Path) -> None:
    """One panel per task (regret against episodes) and one of the across-task mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(3.2 * (len(names) + 1), 3), squeeze=False)
    for ax, name in zip(axes[0], names, strict=False):
        r = results[name]
        for m in (*SHOWN, *ABLATIONS):
            mu, se = (np.asarray(r["regret"][m][x]) for x in ("mean", "se"))
            x = np.arange(1, len(mu) + 1)
            style = "-" if m in SHOWN else ":"
            ax.plot(x, mu, style, label=m, lw=1.5 if m in SHOWN else 1)
            ax.fill_between(x, mu - se, mu + se, alpha=0.15)
        tag = "held out" if r["held_out"] else "choosing"
        ax.set_title(f"{name} ({tag}, K={r['K']})" + ("" if r["status"] == "accepted" else
                                                     "\nrejected: " + r["status"].split(":")[0]),
                     fontsize=8)  # fmt: skip
        ax.set_xlabel("episodes")
    axes[0][0].set_ylabel("normalised regret")
    ax = axes[0][-1]
    if mean:
        x = np.arange(len(mean["budgets"]))
        for m in (*SHOWN, *ABLATIONS):
            mu, se = (np.asarray(mean["regret"][m][k]) for k in ("mean", "se"))
            ax.errorbar(x, mu, yerr=se, label=m, ls="-" if m in SHOWN else ":", capsize=2)
        ax.set_xticks(x, mean["budgets"])
        ax.set_title(f"mean over held-out ({len(mean['tasks'])})", fontsize=8)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    else:
        axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"Saved {path}")


def main(argv=None):
    from torchrl_aops.integrations.zoo.suite import CHOOSING_SET, HELD_OUT, suite_zoo_dir

    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--tasks", default="all", help="comma-separated task names, or 'all'")
    p.add_argument("--experiments", type=int, default=20, help="selection seeds per task")
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--zoo-seed", type=int, default=0, help="the seed the zoos are built with")
    p.add_argument("--fast", action="store_true", help="the tiny zoos (a smoke test)")
    p.add_argument("--fqe-steps", type=int, default=None, help="FQE's num_steps (default: FQE's)")
    p.add_argument("--fqe-option", action="append", default=[], metavar="KEY=VALUE",
                   help="an FQE option (an FQEConfig field, e.g. hidden_sizes=[64,64]; "
                   "repeatable), cached apart from the defaults' fits")  # fmt: skip
    p.add_argument("--cached-only", action="store_true", help="skip tasks whose zoo is not built")
    p.add_argument(
        "--ope",
        default="fqe,model",
        choices=("fqe", "fqe,model"),
        help="OPE sources: FQE (every A-OPS row), plus the model-based estimate (its quality, "
        "OPE alone by it, and A-OPS with both as two sources)",
    )
    p.add_argument("--model-steps", type=int, default=None, help="the model's num_steps")
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=None,
        metavar="JSON",
        help="instead of running tasks, merge the saved results of earlier runs (their "
        "`suite_*.json`, a task in a later file replacing the same task in an earlier one) into "
        "the means, the criteria and the figure",
    )
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--plot", type=Path, default=None,
                   help="the figure (default docs/img/suite.png; --fast: in --out)")  # fmt: skip
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    every = (*CHOOSING_SET, *HELD_OUT)
    tasks = list(every) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",")]
    if unknown := [t for t in tasks if t not in every]:
        raise SystemExit(f"--tasks: expected names from {every}, got {unknown}.")
    if args.cached_only:
        tasks = [t for t in tasks if (suite_zoo_dir(t, fast=args.fast) / "zoo.json").is_file()]
    t0 = time.time()
    if args.merge:  # tasks run apart (one process each), summed up without replaying them
        results = {}
        for saved in args.merge:
            results |= json.loads(Path(saved).read_text())["tasks"]
    else:
        results = {t: run_task(t, args) for t in tasks}
    held = across_tasks(results, held_out_only=True)
    every_accepted = across_tasks(results, held_out_only=False)
    print_across(held, "Mean over the accepted held-out tasks")
    print_across(every_accepted, "Mean over every accepted task")
    for line in criteria(held):
        print(line)
    if held:
        meeting = rows_meeting_the_bar(held)
        print(f"Rows that pass every test: {', '.join(meeting) if meeting else 'none'}")
    bounds = identification_bounds(results, args.fast, args.zoo_seed, args.seed_offset)
    bound_mean = print_bounds(bounds, held)
    print(f"\nSuite wall time {time.time() - t0:.0f}s")
    args.out.mkdir(parents=True, exist_ok=True)
    tag = f"suite{'_fast' if args.fast else ''}_s{args.seed_offset}_n{args.experiments}"
    path = args.out / f"{tag}.json"
    path.write_text(json.dumps({"tasks": results, "held_out_mean": held,
                                "accepted_mean": every_accepted, "bounds": bounds,
                                "held_out_bounds": bound_mean}, indent=1))  # fmt: skip
    print(f"Saved {path}")
    fig = args.plot or (args.out / f"{tag}.png" if args.fast else Path("docs/img/suite.png"))
    plot(results, held or every_accepted, fig)
    return {
        "tasks": results,
        "held_out_mean": held,
        "accepted_mean": every_accepted,
        "bounds": bounds,
        "held_out_bounds": bound_mean,
    }


if __name__ == "__main__":
    main()
