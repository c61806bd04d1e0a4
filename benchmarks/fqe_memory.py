"""Time and peak memory of FQE and fingerprints for K small MLP policies on 100k transitions.

Each configuration runs in its own process (its peak resident set size is its
own): FQE of K policies in one batched fit, the same K in shards of
`--shard-size` one after the other (`fit_fqe_sharded(..., backend="local")`),
and the fingerprints and `(K, K)` distances of the K policies. Steps are
reduced (`--steps`); time per step is what grows with K.

    python benchmarks/fqe_memory.py                       # K=100 and K=1000
    python benchmarks/fqe_memory.py --ks 100 --steps 5    # quick
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _data(n: int, obs_dim: int, seed: int):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, obs_dim, generator=g)
    a = torch.rand(n, 1, generator=g) * 2 - 1
    s2 = s + 0.05 * torch.randn(n, obs_dim, generator=g)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[999::1000] = True
    step = (torch.arange(n) % 1000).unsqueeze(-1)
    return TensorDict(
        {
            "observation": s,
            "action": a,
            "step_count": step,
            ("next", "observation"): s2,
            ("next", "reward"): -(s[:, :1] ** 2),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "truncated"): done,
            ("next", "done"): done,
        },
        [n],
    )


def _policies(k: int, obs_dim: int, seed: int):
    from tensordict.nn import TensorDictModule
    from torch import nn

    torch.manual_seed(seed)
    return [
        TensorDictModule(
            nn.Sequential(
                nn.Linear(obs_dim, 32),
                nn.Tanh(),
                nn.Linear(32, 32),
                nn.Tanh(),
                nn.Linear(32, 1),
                nn.Tanh(),
            ),
            in_keys=["observation"],
            out_keys=["action"],
        )  # fmt: skip
        for _ in range(k)
    ]


def run_one(mode: str, k: int, args) -> dict:
    torch.set_num_threads(args.threads)
    data = _data(args.transitions, 5, args.seed)
    policies = _policies(k, 5, args.seed)
    before = _rss_mb()
    t = time.perf_counter()
    if mode == "fingerprint":
        from torchrl_aops.offline.fingerprint import PolicyFingerprint

        fp = PolicyFingerprint(num_states=args.num_states, seed=args.seed).fit(data)
        d = fp.distances(fp(policies))
        extra = {"distances_shape": list(d.shape)}
    else:
        from torchrl_aops.offline.fqe import FQE

        fqe = FQE(
            policies, gamma=0.99, num_steps=args.steps, min_steps=args.steps,
            early_stopping=False, seed=args.seed, progress=False,
        )  # fmt: skip
        if mode == "fqe":
            res = fqe.fit(data)
        else:
            from torchrl_aops.integrations.ray.fqe import fit_fqe_sharded

            res = fit_fqe_sharded(
                fqe, data, shard_size=args.shard_size, backend="local", torch_threads=None
            )
        extra = {"finite_values": int(torch.isfinite(res.value).sum())}
    return {
        "mode": mode,
        "K": k,
        "seconds": time.perf_counter() - t,
        "rss_before_mb": before,
        "peak_rss_mb": _peak_mb(),
        **extra,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ks", default="100,1000", help="comma-separated K")
    p.add_argument("--steps", type=int, default=10, help="FQE gradient steps (reduced)")
    p.add_argument("--transitions", type=int, default=100_000)
    p.add_argument("--num-states", type=int, default=1000, help="fingerprint states")
    p.add_argument("--shard-size", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modes", default="fqe,sharded,fingerprint")
    p.add_argument("--one", nargs=2, metavar=("MODE", "K"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args.one[0], int(args.one[1]), args)))
        return []
    rows = []
    passthrough = [
        "--steps", str(args.steps), "--transitions", str(args.transitions),
        "--num-states", str(args.num_states), "--shard-size", str(args.shard_size),
        "--threads", str(args.threads), "--seed", str(args.seed),
    ]  # fmt: skip
    for k in (int(x) for x in args.ks.split(",")):
        for mode in args.modes.split(","):
            if mode == "sharded" and k <= args.shard_size:
                continue
            out = subprocess.run(
                [sys.executable, __file__, "--one", mode, str(k), *passthrough],
                capture_output=True, text=True,
            )  # fmt: skip
            if out.returncode != 0:
                rows.append({"mode": mode, "K": k, "error": out.stderr.strip().splitlines()[-1]})
            else:
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            label = f"{mode} (shards of {args.shard_size})" if mode == "sharded" else mode
            if "error" in r:
                print(f"K={k:<6}{label:<24} failed: {r['error']}", flush=True)
            else:
                print(
                    f"K={k:<6}{label:<24}{r['seconds']:>8.1f} s  peak RSS {r['peak_rss_mb']:>7.0f} "
                    f"MiB (data and policies {r['rss_before_mb']:.0f} MiB)",
                    flush=True,
                )
    print(json.dumps({"transitions": args.transitions, "steps": args.steps, "rows": rows}))
    return rows


if __name__ == "__main__":
    main()
