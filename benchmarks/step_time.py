"""Median time of one `observe` + `suggest` step of the selector, on one thread.

python benchmarks/step_time.py --policies 50 1000 --steps 60
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import time

import numpy as np
import torch

from torchrl_aops import ActivePolicySelector, action_distances
from torchrl_aops.selection.synthetic import make_policy_set


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--policies", type=int, nargs="+", default=[50, 1000])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--acquisition", default="ucb")
    p.add_argument("--kernel", default="matern12+52", help="the selector's kernel")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    for k in args.policies:
        ps = make_policy_set(k, num_states=100, seed=0)
        d = action_distances(ps.actions)
        sel = ActivePolicySelector(
            d, ope=ps.ope, acquisition=args.acquisition, kernel=args.kernel, seed=0
        )
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        a = sel.suggest()
        first = time.perf_counter() - t0
        every, times = [], []
        for i in range(args.warmup + args.steps):
            t0 = time.perf_counter()
            sel.observe(a, ps.rollout(a, rng))
            a = sel.suggest()
            every.append(time.perf_counter() - t0)
            if i >= args.warmup:
                times.append(every[-1])
        print(
            f"K={k:5d}: first fit + suggest {1000 * first:8.1f} ms; observe + suggest "
            f"mean over all {len(every)} steps (refits included) "
            f"{1000 * statistics.fmean(every):7.1f} ms; after {args.warmup} warm-up steps "
            f"median {1000 * statistics.median(times):7.2f} ms, "
            f"p90 {1000 * np.percentile(times, 90):7.2f} ms"
        )


if __name__ == "__main__":
    main()
