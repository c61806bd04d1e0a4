"""FQE's cost against its quality: today's defaults and cheaper settings, side by side.

On one ground-truth zoo (built on first use into the cache, see
``benchmarks/build_zoo.py``) this fits FQE once per setting and FQE seed, in
one process on one thread, and prints for each: CPU and wall time, the gradient steps
the policies ran (early stopping), Spearman rank correlation with the true
values, normalised regret@1 of FQE's top pick and normalised MAE. A setting is
a name and FQE options (``FQEConfig`` fields); ``default`` is FQE's defaults.

Run::

    python benchmarks/fqe_cost.py --zoo cartpole_swingup                 # the main job's zoo
    python benchmarks/fqe_cost.py --zoo cartpole_swingup_offline --fast  # a smoke test
    python benchmarks/fqe_cost.py --zoo suite_walker_stand               # a task of the suite
    python benchmarks/fqe_cost.py --setting "w64=hidden_sizes=[64,64]" --setting default= \\
        --fqe-seeds 2
    python benchmarks/fqe_cost.py --setting default= --fqe-seeds 2 --first-fqe-seed 1  # seeds 1, 2
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import time

import numpy as np
import torch
from offline_quality import quality

from torchrl_aops.offline.fqe import FQE, FQEConfig

# name -> FQE options; "default" is FQE's defaults.
SETTINGS = {
    "default": [],
    "w64": ["hidden_sizes=[64, 64]"],
    "w64_half": ["hidden_sizes=[64, 64]", "num_steps=3000", "tau=0.4"],
}


def load_zoo(name: str, *, seed: int, fast: bool):
    from torchrl_aops.integrations.zoo import get_zoo
    from torchrl_aops.integrations.zoo.offline import (
        NOISY_OFFLINE_ZOO_NAME,
        OFFLINE_ZOO_NAME,
        get_offline_zoo,
    )

    if name.startswith(
        "suite_"
    ):  # a task of the suite (benchmarks/suite.py), e.g. suite_walker_stand
        from torchrl_aops.integrations.zoo.suite import get_suite_zoo

        return get_suite_zoo(name.removeprefix("suite_"), seed=seed, fast=fast, log=print)
    if name in (OFFLINE_ZOO_NAME, NOISY_OFFLINE_ZOO_NAME):
        variant = "noisy" if name == NOISY_OFFLINE_ZOO_NAME else "deterministic"
        return get_offline_zoo(seed=seed, fast=fast, variant=variant, log=print)
    return get_zoo(name, seed=seed, fast=fast, log=print)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--zoo", default="cartpole_swingup")
    parser.add_argument("--fast", action="store_true", help="the zoo's tiny build (a smoke test)")
    parser.add_argument("--seed", type=int, default=0, help="zoo seed")
    parser.add_argument("--fqe-seeds", type=int, default=1, help="FQE seeds F .. F+N-1")
    parser.add_argument("--first-fqe-seed", type=int, default=0, metavar="F", help="(default 0)")
    parser.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="NAME=KEY=VALUE[;KEY=VALUE]",
        help="a setting to compare, in this order (repeatable; `default=` for FQE's defaults; "
        "without it: " + ", ".join(SETTINGS) + ")",
    )
    parser.add_argument("--save", default=None, metavar="PATH", help="every fit's values, JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    settings = dict(SETTINGS)
    if args.setting:
        settings = {}
        for item in args.setting:
            name, _, opts = item.partition("=")
            settings[name] = [o for o in opts.split(";") if o]
    zoo = load_zoo(args.zoo, seed=args.seed, fast=args.fast)
    truth = zoo.true_values.numpy()
    print(f"zoo {zoo.name}: K={len(zoo.policies)}, {len(zoo.dataset)} transitions", flush=True)
    rows, saved = [], {}
    for name, options in settings.items():
        config = FQEConfig.from_options(options, gamma=zoo.gamma, progress=False)
        for fqe_seed in range(args.first_fqe_seed, args.first_fqe_seed + args.fqe_seeds):
            t, cpu = time.perf_counter(), time.process_time()
            result = FQE(zoo.policies, config.replace(seed=fqe_seed)).fit(zoo.dataset)
            seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
            q = quality(result.value.numpy(), truth)
            row = dict(setting=name, fqe_seed=fqe_seed, seconds=seconds, cpu_s=cpu, **q)
            row["mean_steps"] = float(result.num_steps.float().mean())
            rows.append(row)
            saved[f"{name}/{fqe_seed}"] = {
                "options": config.to_dict(changed_only=True),
                "value": result.value.tolist(),
                "stderr": result.stderr.tolist(),
                "num_steps": result.num_steps.tolist(),
                **row,
            }
            print(
                f"{name:<10} seed {fqe_seed}: {seconds:7.1f}s ({cpu:.1f}s CPU)  "
                f"steps {row['mean_steps']:6.0f}  "
                f"spearman {q['spearman']:.3f}  regret@1 {q['regret@1']:.3f}  nMAE {q['nmae']:.3f}",
                flush=True,
            )
            if args.save:
                with open(args.save, "w") as f:
                    json.dump({"zoo": zoo.name, "truth": truth.tolist(), "fits": saved}, f)
    load = os.getloadavg()[0]
    print(f"\nsetting      cpu_s  x_faster  spearman  regret@1  nMAE   (load {load:.1f})")
    base = np.mean([r["cpu_s"] for r in rows if r["setting"] == "default"] or [np.nan])
    for name in settings:
        sub = [r for r in rows if r["setting"] == name]
        keys = ("cpu_s", "spearman", "regret@1", "nmae")
        mean = {k: float(np.mean([r[k] for r in sub])) for k in keys}
        print(
            f"{name:<10} {mean['cpu_s']:7.1f}  {base / mean['cpu_s']:8.2f}  "
            f"{mean['spearman']:8.3f}  {mean['regret@1']:8.3f}  {mean['nmae']:5.3f}"
        )


if __name__ == "__main__":
    main()
