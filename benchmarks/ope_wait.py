"""What `--ope-wait` costs in regret: the first episodes chosen before the estimates arrive.

With `ope_wait=f` a run's first `floor(f * budget)` episodes may start while the
off-policy estimates train in the background; where episodes are cheap (a simulator)
the estimates arrive after all of them, which is the case replayed here (the worst one):
A-OPS chooses those episodes from the fingerprints and returns alone (a selector without
OPE), then the estimates join as the run does it (a selector with them, the returns so
far replayed into it) and it goes on to `budget`. The regret of the pick at `budget`
is compared with `f=0` (today's run, waiting for the estimates) on the same draws.

Sources (as `benchmarks/calibration.py`): `released` (the A-OPS authors' cartpole_swingup
policies, K=50 subsets, seeds from --seed-offset) and `suite:TASK,...` (the built suite
zoos; nothing is trained). Budgets: 1, 5, 10, 25, 50, 100 for the released data,
1, 2, K/2, K, 2K, 4K for a suite zoo.

Run::

    python benchmarks/ope_wait.py --seed-offset 805 --experiments 30      # choosing seeds
    python benchmarks/ope_wait.py --source suite:reacher_easy,finger_spin,cheetah_run,cartpole_v1 \\
        --experiments 20 --seed-offset 5000                              # held out
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibration import released_tasks, suite_tasks  # noqa: E402
from paper_experiments import DEFAULT_DATA, mean_se  # noqa: E402

from torchrl_aops import ActivePolicySelector  # noqa: E402


def regret_at(task, budget: int, hidden: int, seed: int) -> float:
    """Normalised regret of the pick after `budget` returns, the first `hidden` of them
    chosen without the OPE estimates (which then join, the returns replayed)."""
    truth = task.truth
    gap = float(truth.max() - truth.min()) or 1.0
    sel = ActivePolicySelector(task.distances, None if hidden else task.ope, seed=seed)
    used = np.zeros(len(truth), dtype=int)
    history: list[tuple[int, float]] = []
    for n in range(budget):
        if hidden and n == hidden:  # the estimates arrive: a new source, the log replayed
            sel = ActivePolicySelector(task.distances, task.ope, seed=seed)
            for k, r in history:
                sel.observe(k, r)
        k = sel.suggest()
        r = float(task.returns[k, task.draws[k, used[k]]])
        used[k] += 1
        history.append((k, r))
        sel.observe(k, r)
    if hidden >= budget:  # arrived after the last episode: the report's posterior has them
        sel = ActivePolicySelector(task.distances, task.ope, seed=seed)
        for k, r in history:
            sel.observe(k, r)
    return float(truth.max() - truth[sel.recommend()]) / gap


def budgets_of(task, released: bool) -> list[int]:
    k = len(task.truth)
    return [1, 5, 10, 25, 50, 100] if released else [1, 2, k // 2, k, 2 * k, 4 * k]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--source", default="released")
    p.add_argument("--data", default=str(DEFAULT_DATA))
    p.add_argument("--experiments", type=int, default=30)
    p.add_argument("--seed-offset", type=int, default=805)
    p.add_argument("--num-policies", type=int, default=50)
    p.add_argument("--waits", default="0,0.1,0.25,0.5")
    p.add_argument("--fast", action="store_true")
    p.add_argument("--fqe-steps", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    waits = [float(w) for w in args.waits.split(",")]
    released = args.source == "released"
    args.steps, args.anytime_steps = 100, 0  # what calibration's loaders read
    if released:
        tasks = released_tasks(args)
    else:
        names = args.source.removeprefix("suite:").split(",")
        args.steps = 0
        tasks = []
        for name in names:  # each zoo's draws long enough for its 4K
            from torchrl_aops.integrations.zoo.suite import get_suite_zoo

            k = len(get_suite_zoo(name, seed=0, fast=args.fast, log=lambda *a: None).true_values)
            args.steps = 4 * k
            tasks += suite_tasks([name], args)
    t0 = time.perf_counter()
    groups: dict[str, dict[float, dict[int, list[float]]]] = {}
    for i, task in enumerate(tasks):
        name = "released" if released else task.name.split(" seed ")[0]
        seed = int(task.name.rsplit(" ", 1)[1])
        per = groups.setdefault(name, {w: {} for w in waits})
        for w in waits:
            for b in budgets_of(task, released):
                per[w].setdefault(b, []).append(regret_at(task, b, math.floor(w * b), seed))
        if (i + 1) % 10 == 0:
            print(f"  {i + 1}/{len(tasks)} replays, {time.perf_counter() - t0:.0f} s", flush=True)
    out = {}
    for name, per in groups.items():
        print(f"\n== {name}: mean normalised regret (s.e.) at each budget; the first "
              "floor(f * budget) episodes chosen before the estimates arrive")  # fmt: skip
        budgets = sorted(per[waits[0]])
        print("  ope_wait " + "".join(f"{b:>15}" for b in budgets))
        for w in waits:
            cells = [mean_se(per[w][b]) for b in budgets]
            print(f"  {w:8.2f} " + "".join(f"{m:9.3f} ({s:.3f})" for m, s in cells))
        out[name] = {w: {b: mean_se(per[w][b]) for b in budgets} for w in waits}
    if len(groups) > 1:  # the mean over the tasks at each budget position
        print("\n== mean over the tasks (budgets 1, 2, K/2, K, 2K, 4K)")
        for w in waits:
            cols = []
            for j in range(6):  # per task (mean, s.e.) at its j-th budget; their mean
                cells = [mean_se(p[w][sorted(p[w])[j]]) for p in groups.values()]
                m = float(np.mean([c[0] for c in cells]))
                cols.append((m, math.sqrt(sum(c[1] ** 2 for c in cells)) / len(cells)))
            print(f"  {w:8.2f} " + "".join(f"{m:9.3f} ({s:.3f})" for m, s in cols))
    print(f"\n{len(tasks)} replays x {len(waits)} waits in {time.perf_counter() - t0:.0f} s")
    return out


if __name__ == "__main__":
    main()
