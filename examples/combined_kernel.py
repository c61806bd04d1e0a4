"""Combine the action-fingerprint kernel with a distance between checkpoints' training steps.

Any GPyTorch kernel over policy indices can be the selector's `kernel=`; here the
sum of two scaled distance kernels, one of the fingerprint distance (how
differently two checkpoints act on the same offline states) and one of the
distance between their training steps (checkpoints saved at similar points of
training often perform alike, whatever their run):

    kernel = scaled_distance_kernel(d_fingerprint) + scaled_distance_kernel(d_steps)

Every policy of the cartpole swingup zoo gets a bank of real simulator episodes;
each selection seed replays them in a seeded order (both kernels see the same
returns), and the simple regret of the recommendation is measured against the
zoo's true values. No OPE, so the kernels alone decide what a return teaches.

    python examples/combined_kernel.py                   # tiny test zoo: seconds
    python examples/combined_kernel.py --full --episodes 6 --budget 24 --seeds 20
                                                         # the main job's zoo (24 TD3 snapshots)
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import statistics
from dataclasses import dataclass

import torch
from torchrl_aops.integrations.main_job import ZooEnv
from torchrl_aops.integrations.zoo import default_zoo_dir, get_zoo

from torchrl_aops import ActivePolicySelector
from torchrl_aops.offline.fingerprint import PolicyFingerprint
from torchrl_aops.selection.models.kernels import scaled_distance_kernel
from torchrl_aops.workflow.rollouts import RolloutRunner

ZOO = "cartpole_swingup"


@dataclass
class Args:
    full: bool = False  # the main job's zoo (24 TD3 snapshots) instead of the tiny test zoo
    zoo_dir: str | None = None  # where the zoo is cached (default: the package cache)
    # (the tiny zoo goes beside the main one, `<cache>/zoo/cartpole_swingup-fast`, never over it)
    episodes: int = 2  # real episodes banked per policy
    budget: int = 6  # rollouts per selection run
    seeds: int = 3  # selection runs per kernel
    num_states: int = 200  # fingerprint states


def parse_args() -> Args:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            p.add_argument(flag, action="store_true")
        else:
            p.add_argument(flag, type=int if f.type == "int" else str, default=f.default)
    return Args(**vars(p.parse_args()))


def training_steps(names: list[str]) -> torch.Tensor:
    """`(K,)` training frames of each checkpoint, from zoo names `seed<r>_frames<n>`."""
    return torch.tensor([float(re.search(r"frames(\d+)", n).group(1)) for n in names])


def run(sel: ActivePolicySelector, bank: list[list[float]], budget: int, seed: int) -> list[int]:
    """Recommendations after each of `budget` rollouts; policy k's j-th rollout is bank[k][..]."""
    g = torch.Generator().manual_seed(seed)
    order = [torch.randperm(len(b), generator=g).tolist() for b in bank]
    used = [0] * len(bank)
    picks = []
    for _ in range(budget):
        k = sel.suggest()
        sel.observe(k, bank[k][order[k][used[k] % len(bank[k])]])
        used[k] += 1
        picks.append(sel.recommend())
    return picks


args = parse_args()
torch.set_num_threads(1)
zoo_dir = args.zoo_dir
if zoo_dir is None and not args.full:
    zoo_dir = default_zoo_dir(ZOO).with_name(f"{ZOO}-fast")
zoo = get_zoo(ZOO, zoo_dir, fast=not args.full)
k = len(zoo.policies)
cap = zoo.info.get("train_config", {}).get("max_steps")
fp = PolicyFingerprint(num_states=args.num_states, seed=0).fit(zoo.dataset)
d_fp = fp.distances(fp(zoo.policies)).double()
steps = training_steps(zoo.policy_names)
d_steps = (steps[:, None] - steps[None, :]).abs().double()
print(f"zoo: {k} policies, training frames {int(steps.min())}..{int(steps.max())}")

env = ZooEnv(ZOO, seed=0, max_steps=None if cap == 1000 else cap)
with RolloutRunner(env, gamma=zoo.gamma, max_steps=cap) as runner:
    bank = [
        [runner.run(p, seed=1000 * i + j).discounted_return for j in range(args.episodes)]
        for i, p in enumerate(zoo.policies)
    ]

truth = zoo.true_values.double()
kernels = {
    "fingerprint": "matern12+52",
    "fingerprint + steps": scaled_distance_kernel(d_fp) + scaled_distance_kernel(d_steps),
}
regret: dict[str, list[list[float]]] = {name: [] for name in kernels}
for name, kernel in kernels.items():
    for seed in range(args.seeds):
        sel = ActivePolicySelector(d_fp, kernel=kernel, seed=seed)
        picks = run(sel, bank, args.budget, seed)
        regret[name].append([float(truth.max() - truth[j]) for j in picks])

marks = sorted({1, max(1, args.budget // 4), max(1, args.budget // 2), args.budget})
print(f"simple regret, mean ± s.e. over {args.seeds} seeds (best-worst gap "
      f"{float(truth.max() - truth.min()):.2f})")  # fmt: skip
print(f"{'kernel':22s}" + "".join(f"{m:>14d}" for m in marks))
for name, rows in regret.items():
    cells = []
    for m in marks:
        col = [r[m - 1] for r in rows]
        se = statistics.stdev(col) / len(col) ** 0.5 if len(col) > 1 else 0.0
        cells.append(f"{statistics.fmean(col):8.2f} ±{se:4.2f}")
    print(f"{name:22s}" + "".join(cells))
