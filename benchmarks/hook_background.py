"""What the hook's `estimate_in_background` costs: rounds run without their snapshot's estimate.

The Trainer hook adds a snapshot every `every` optimisation steps and runs
`episodes_per_round` episodes. Waiting, the snapshot's FQE value enters the selector
before its round; with `estimate_in_background=True` FQE trains in a thread while the
trainer goes on, the round's episodes are chosen without it, and it joins at the next
step (or at `recommendation()`). Replayed here from stored returns (selector time only)
on the built suite zoos: the snapshots arrive in training order (by training step, the
runs interleaved, as a sweep whose snapshots one hook evaluates), two episodes a round
(the hook's default), and the regret of the pick after each round (what
`recommendation()` returns then, every estimate joined) is compared on the same draws.

Run::

    python benchmarks/hook_background.py --experiments 20 --seed-offset 5000
    python benchmarks/hook_background.py --source suite:cartpole_v1 --episodes 1
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from calibration import Task, suite_tasks  # noqa: E402
from paper_experiments import mean_se  # noqa: E402

from torchrl_aops import ActivePolicySelector  # noqa: E402

HELD_OUT = "suite:reacher_easy,finger_spin,cheetah_run,cartpole_v1"


def training_order(names: list[str]) -> list[int]:
    """Indices of `names` (``<run>_step<NNNNN>``) by training step, then run name."""

    def key(i: int) -> tuple[int, str]:
        found = re.search(r"step(\d+)$", names[i])
        return (int(found.group(1)) if found else 0, names[i])

    return sorted(range(len(names)), key=key)


def replay(task: Task, order: list[int], episodes: int, seed: int, background: bool) -> list:
    """Normalised regret of the pick after each round of the hook's protocol."""
    truth = task.truth
    gap = float(truth.max() - truth.min()) or 1.0
    ope = np.asarray(task.ope, dtype=np.float64).reshape(-1, len(truth))[0]
    used = np.zeros(len(truth), dtype=int)
    sel: ActivePolicySelector | None = None
    regrets = []
    for i, k in enumerate(order):
        if sel is None:
            sel = ActivePolicySelector(
                torch.zeros(1, 1, dtype=torch.float64), ope=[float(ope[k])], seed=seed
            )
        else:
            if background:  # the previous snapshot's estimate joins at this step
                sel.set_ope(i - 1, [float(ope[order[i - 1]])])
            row = task.distances[np.ix_([k], order[:i])][0]
            value = float("nan") if background else float(ope[k])
            sel.add_policy(torch.as_tensor(row, dtype=torch.float64), ope=[value])
        for _ in range(episodes):
            j = sel.suggest()
            p = order[j]
            sel.observe(j, float(task.returns[p, task.draws[p, used[p]]]))
            used[p] += 1
        if background:  # `recommendation()` joins what is still training before it answers
            sel.set_ope(i, [float(ope[k])])
        pick = order[int(np.argmax(sel.joint_posterior().mean.numpy()))]
        regrets.append((float(truth.max()) - float(truth[pick])) / gap)
    return regrets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", default=HELD_OUT)
    parser.add_argument("--experiments", type=int, default=20)
    parser.add_argument("--seed-offset", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per round")
    parser.add_argument("--fast", action="store_true")
    parser.add_argument("--fqe-steps", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.source.startswith("suite:"):
        parser.error("--source: expected suite:TASK[,TASK...]")
    args.steps = 4 * 24 * args.episodes  # draws enough for every round
    args.anytime_steps = 0
    names = args.source.split(":", 1)[1].split(",")
    from torchrl_aops.integrations.zoo.suite import get_suite_zoo

    t0 = time.perf_counter()
    for name in names:
        tasks = suite_tasks([name], args)
        if not tasks:
            continue
        zoo = get_suite_zoo(name, seed=0, fast=args.fast, log=lambda *a: None)
        order = training_order(list(zoo.policy_names))
        k = len(order)
        rounds = sorted({1, k // 4, k // 2, 3 * k // 4, k} - {0})
        curves = {
            mode: np.array([
                replay(t, order, args.episodes, args.seed_offset + e, mode == "background")
                for e, t in enumerate(tasks)
            ])
            for mode in ("wait", "background")
        }  # fmt: skip
        print(f"\n== {name}: K={k}, {args.episodes} episodes a round, {len(tasks)} runs")
        print("after round   " + "".join(f"{r:>16d}" for r in rounds))
        for mode, c in curves.items():
            cells = "".join(
                "{:>16}".format("{:.3f} ± {:.3f}".format(*mean_se(c[:, r - 1]))) for r in rounds
            )
            print(f"{mode:<13}{cells}")
        same = float((curves["wait"] == curves["background"]).mean())
        print(f"same regret in {same:.2f} of the (run, round) pairs")
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
