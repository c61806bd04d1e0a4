"""Rebuild the ground-truth policy zoos (trained candidates, offline dataset, true values).

Run from the repository root::

    python benchmarks/build_zoo.py                       # every zoo into the cache
    python benchmarks/build_zoo.py --zoo cartpole_swingup --out /tmp/zoo --fast
    python benchmarks/build_zoo.py --zoo cartpole_swingup --ship   # rebuild data/zoo/ too

The cache is ``$TORCHRL_AOPS_CACHE/zoo/<name>`` (default ``~/.cache/torchrl_aops``).
Prints each stage's time, the spread of the true values and their standard errors.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torchrl_aops.integrations.zoo import (
    ALL_ZOO_NAMES,
    NOISY_OFFLINE_ZOO_NAME,
    OFFLINE_ZOO_NAME,
    build_offline_zoo,
    build_zoo,
)
from torchrl_aops.integrations.zoo.prebuilt import ship

MAIN_ZOO = "cartpole_swingup"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--zoo", choices=[*ALL_ZOO_NAMES, "all"], default="all", help="which zoo to build"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="parent directory (default: the cache)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of training, data and evaluation")
    parser.add_argument("--fast", action="store_true", help="tiny build for smoke tests (seconds)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument(
        "--ship",
        action="store_true",
        help="also write the built zoo as the checkout's prebuilt copy (data/zoo/NAME, with "
        "its MANIFEST.json; the main job's zoo only)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = ALL_ZOO_NAMES if args.zoo == "all" else (args.zoo,)
    for name in names:
        t = time.perf_counter()
        out = None if args.out is None else args.out / name
        if name in (OFFLINE_ZOO_NAME, NOISY_OFFLINE_ZOO_NAME):
            variant = "noisy" if name == NOISY_OFFLINE_ZOO_NAME else "deterministic"
            zoo = build_offline_zoo(out, seed=args.seed, fast=args.fast, variant=variant, log=print)
        else:
            zoo = build_zoo(name, out, seed=args.seed, fast=args.fast, log=print)
        v, se = zoo.true_values, zoo.true_stderr
        print(
            f"{name}: K={len(zoo.policies)} built in {time.perf_counter() - t:.1f}s; "
            f"true values {v.min():.3f}..{v.max():.3f} (mean {v.mean():.3f}), "
            f"stderr median {se.median():.4f} max {se.max():.4f}, "
            f"n_episodes {int(zoo.n_episodes[0])}, dataset {len(zoo.dataset)} transitions"
        )
        for n, m, s in zip(zoo.policy_names, v.tolist(), se.tolist(), strict=True):
            print(f"  {n:<22} {m:9.3f} ± {s:.3f}")
        if args.ship:
            if name != MAIN_ZOO or args.fast:
                parser.error(f"--ship writes the main job's zoo ({MAIN_ZOO}, not --fast) only")
            print(f"shipped: {ship(name, zoo.path)}")


if __name__ == "__main__":
    main()
