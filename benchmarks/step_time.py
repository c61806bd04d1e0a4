"""Time of the selector's steps at sweep scale, on one thread, every step counted.

For each K: the first call (the first fit from scratch and a suggestion), then
`observe` + `suggest` over the first `--steps` steps (refits included: the mean,
the slowest, the median), then a batch `suggest(n)` against a single
`suggest()` from the same state, right after an `observe` (each pays for the
same update, a refit included when one is due).

python benchmarks/step_time.py --policies 50 1000 5000 --steps 100
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import copy
import resource
import statistics
import time

import numpy as np
import torch

from torchrl_aops import ActivePolicySelector, action_distances
from torchrl_aops.selection.synthetic import make_policy_set


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--policies", type=int, nargs="+", default=[50, 1000])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--batch", type=int, default=32, help="the batch size of suggest(n)")
    p.add_argument("--repeats", type=int, default=5, help="timings of suggest() and suggest(n)")
    p.add_argument("--states", type=int, default=100, help="fingerprint states per policy")
    p.add_argument("--acquisition", default="ucb")
    p.add_argument("--kernel", default="matern12+52", help="the selector's kernel")
    p.add_argument(
        "--fit-policies",
        default="default",
        help="the selector's fit_policies ('none': every policy in every fit; default: its "
        "default)",
    )
    args = p.parse_args(argv)
    options = {}
    if args.fit_policies.lower() != "default":
        options["fit_policies"] = (
            None if args.fit_policies.lower() == "none" else int(args.fit_policies)
        )
    torch.set_num_threads(1)
    for k in args.policies:
        ps = make_policy_set(k, num_states=args.states, seed=0)
        d = action_distances(ps.actions)
        sel = ActivePolicySelector(
            d,
            ope=ps.ope,
            acquisition=args.acquisition,
            kernel=args.kernel,
            seed=0,
            **options,
        )
        rng = np.random.default_rng(0)
        a, first = _timed(sel.suggest)
        every = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            sel.observe(a, ps.rollout(a, rng))
            a = sel.suggest()
            every.append(time.perf_counter() - t0)
        one, batch = [], []
        for _ in range(args.repeats):
            # From the same state (one more return, its update not done yet): one suggestion,
            # and a batch on an exact copy.
            sel.observe(a, ps.rollout(a, rng))
            twin = copy.deepcopy(sel)
            a, t = _timed(sel.suggest)
            one.append(t)
            _, t = _timed(lambda s=twin: s.suggest(args.batch))
            batch.append(t)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        mean, med = 1000 * statistics.fmean(every), 1000 * statistics.median(every)
        t_one, t_batch = 1000 * statistics.fmean(one), 1000 * statistics.fmean(batch)
        print(
            f"K={k:5d}: first fit + suggest {1000 * first:8.1f} ms; observe + suggest over the "
            f"first {len(every)} steps (refits included): mean {mean:7.1f} ms, "
            f"max {1000 * max(every):7.1f} ms, median {med:6.2f} ms; suggest() {t_one:7.1f} ms, "
            f"suggest({args.batch}) {t_batch:7.1f} ms ({t_batch / t_one:.1f}x); "
            f"peak RSS {peak:.0f} MiB",
            flush=True,
        )


if __name__ == "__main__":
    main()
