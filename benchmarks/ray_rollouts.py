"""Real episodes per minute: the thread backend next to Ray actors, and a worker killed midway.

dm-control cartpole swingup (`--max-steps` steps per episode) with small MLP
policies. For each backend and number of workers, `--episodes` episodes run
through `RolloutRunner.run_many` (each free worker refilled at once); the
time counts everything from the first request to the last return, Ray
actors' start-up included. Then a budget of `--budget` episodes on 2 Ray
workers, once as is and once with one actor killed (`ray.kill`) after half
of them (start-up included): the killed worker's episode is rerun on a fresh
actor with its seed.

    python benchmarks/ray_rollouts.py                 # ~10 min on 2 cores
    python benchmarks/ray_rollouts.py --episodes 4 --budget 6 --max-steps 100
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_aops.workflow.rollouts import RolloutRunner

ENV = "dm_control:cartpole/swingup"


def _policies(n: int) -> list[TensorDictModule]:
    out = []
    for i in range(n):
        torch.manual_seed(i)
        net = nn.Sequential(nn.Linear(5, 64), nn.Tanh(), nn.Linear(64, 1), nn.Tanh())
        out.append(TensorDictModule(net, in_keys=["observation"], out_keys=["action"]))
    return out


def _run(
    runner: RolloutRunner, policies, n: int, kill_after: int | None = None, warm: bool = True
) -> dict:
    import ray

    t0 = time.perf_counter()
    if warm:  # start every worker (env built, policy shipped) before the clock
        list(runner.run_many((policies[0], 1) for _ in range(runner.num_workers)))
    start_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = {}
    requests = ((policies[i % len(policies)], 1000 + i) for i in range(n))
    for i, res in runner.run_many(requests):
        results[i] = res
        if kill_after is not None and len(results) == kill_after:
            ray.kill(runner._plugin.actors[0], no_restart=True)
    wall = time.perf_counter() - t0
    return {
        "start_s": start_s,
        "episodes": len(results),
        "wall_s": wall,
        "episodes_per_min": 60 * len(results) / wall,
        "episode_s_mean": sum(r.wall_time for r in results.values()) / len(results),
        "returns": [results[i].discounted_return for i in range(n)],
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=12, help="episodes per throughput run")
    p.add_argument("--budget", type=int, default=24, help="episodes of the kill run")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--workers", default="1,2")
    args = p.parse_args(argv)
    import ray

    torch.set_num_threads(1)
    policies = _policies(4)
    out: dict = {"env": ENV, "max_steps": args.max_steps, "throughput": [], "kill": {}}
    workers = [int(w) for w in args.workers.split(",")]
    for w in workers:
        with RolloutRunner(ENV, max_steps=args.max_steps, num_workers=w) as runner:
            out["throughput"].append(
                {"backend": "thread", "workers": w, **_run(runner, policies, args.episodes)}
            )
    t = time.perf_counter()
    ray.init(num_cpus=max(workers), include_dashboard=False, log_to_driver=False)
    out["ray_init_s"] = time.perf_counter() - t
    try:
        for w in workers:
            with RolloutRunner(
                ENV, max_steps=args.max_steps, num_workers=w, backend="ray"
            ) as runner:
                out["throughput"].append(
                    {"backend": "ray", "workers": w, **_run(runner, policies, args.episodes)}
                )
        for name, kill in (("no kill", None), ("one actor killed midway", args.budget // 2)):
            with RolloutRunner(
                ENV, max_steps=args.max_steps, num_workers=2, backend="ray"
            ) as runner:
                res = _run(runner, policies, args.budget, kill_after=kill, warm=False)
                res["restarts"] = runner._plugin.restarts
                out["kill"][name] = res
    finally:
        ray.shutdown()
    same = (
        all(r["returns"] == out["throughput"][0]["returns"] for r in out["throughput"])
        and out["kill"]["no kill"]["returns"] == out["kill"]["one actor killed midway"]["returns"]
    )
    print(f"{ENV}, {args.max_steps} steps per episode; ray.init {out['ray_init_s']:.1f} s")
    print(
        f"{'backend':<8}{'workers':>8}{'start-up s':>12}{'episodes':>10}{'wall s':>9}"
        f"{'episodes/min':>14}{'s/episode':>11}"
    )
    for r in out["throughput"]:
        print(
            f"{r['backend']:<8}{r['workers']:>8}{r['start_s']:>12.1f}{r['episodes']:>10}"
            f"{r['wall_s']:>9.1f}{r['episodes_per_min']:>14.1f}{r['episode_s_mean']:>11.2f}"
        )
    for name, r in out["kill"].items():
        print(
            f"budget {args.budget} on 2 Ray workers, {name}: {r['wall_s']:.1f} s "
            f"({r['restarts']} restart{'s' if r['restarts'] != 1 else ''})"
        )
    print(f"returns identical across backends, workers and the kill: {same}")
    out["identical_returns"] = same
    for r in [*out["throughput"], *out["kill"].values()]:
        r.pop("returns")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
