"""FQE speed: K policies in one batched fit vs K single-policy fits, side by side.

Builds a synthetic cartpole-like dataset (5-d observations, 1-d actions in
[-1, 1], rewards in [0, 1], 1000-step episodes with `is_init` at starts) and K
small tanh MLP actors, then times `FQE(policies).fit(data)` against
`FQE([p]).fit(data)` for each p, with the same settings and early stopping off
(so both do exactly `--steps` gradient steps), once with one thread and once
with torch's default thread count.

Run: `python benchmarks/fqe_speed.py --policies 20 --steps 300 --transitions 50000`.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_aops.offline.fqe import FQE


def make_data(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 5, generator=g)
    act = torch.rand(n, 1, generator=g) * 2 - 1
    nxt = obs + 0.05 * torch.randn(n, 5, generator=g) + 0.05 * act
    reward = torch.sigmoid(nxt[:, :1] * 2)  # in [0, 1]
    t = torch.arange(n) % 1000
    return TensorDict(
        {
            "observation": obs,
            "action": act,
            "is_init": (t == 0).unsqueeze(-1),
            ("next", "observation"): nxt,
            ("next", "reward"): reward,
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "done"): (t == 999).unsqueeze(-1),
        },
        batch_size=[n],
    )


def make_policies(k: int) -> list:
    torch.manual_seed(1)
    return [
        TensorDictModule(
            torch.nn.Sequential(
                torch.nn.Linear(5, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1), torch.nn.Tanh()
            ),
            ["observation"],
            ["action"],
        )
        for _ in range(k)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", "-K", type=int, default=20)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument(
        "--num-bootstrap", type=int, default=None, help="critics per policy (default: FQE's)"
    )
    parser.add_argument(
        "--hidden", type=int, nargs="+", default=None, help="hidden sizes (default: FQE's)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=[1, 0],
        help="thread counts to measure; 0 means torch's default",
    )
    parser.add_argument("--skip-single", action="store_true", help="only time the batched fit")
    args = parser.parse_args()

    default_threads = torch.get_num_threads()
    data = make_data(args.transitions)
    policies = make_policies(args.policies)
    kw = dict(
        num_steps=args.steps, batch_size=args.batch_size, early_stopping=False, progress=False
    )
    if args.num_bootstrap:
        kw["num_bootstrap"] = args.num_bootstrap
    if args.hidden:
        kw["hidden_sizes"] = tuple(args.hidden)
    cfg = FQE(policies[:1], **kw)
    print(
        f"K={args.policies} transitions={args.transitions} steps={args.steps} "
        f"batch={args.batch_size} B={cfg.num_bootstrap} hidden={cfg.hidden_sizes} "
        f"lstd_every={cfg.lstd_every}"
    )
    for threads in args.threads:
        torch.set_num_threads(threads or default_threads)
        t0 = time.perf_counter()
        batched = FQE(policies, **kw).fit(data)
        t_batched = time.perf_counter() - t0
        samples = args.steps * args.batch_size * args.policies
        line = (
            f"threads={torch.get_num_threads()}: batched {t_batched:7.2f} s "
            f"({samples / t_batched:,.0f} policy-transitions/s)"
        )
        if not args.skip_single:
            t0 = time.perf_counter()
            singles = [FQE([p], **kw).fit(data).value for p in policies]
            t_single = time.perf_counter() - t0
            gap = (batched.value - torch.cat(singles)).abs().max().item()
            line += (
                f" | one at a time {t_single:7.2f} s ({samples / t_single:,.0f}/s)"
                f" | speed-up {t_single / t_batched:5.2f}x | max |value gap| {gap:.2e}"
            )
        print(line, flush=True)


if __name__ == "__main__":
    main()
