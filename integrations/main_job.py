"""The main job on an embedded default: pick the best cartpole swingup checkpoint.

`python -m torchrl_aops.integrations.main_job [--budget 12] [--out aops_main_job] [--fast]`

Runs the real pipeline end to end on data that ships with nothing but code:

1. the dm-control cartpole swingup policy zoo
   (:func:`torchrl_aops.integrations.zoo.get_zoo`): 24 TD3 snapshots, an
   offline dataset and the true value of every snapshot; built on the first
   run (about 5 minutes on 2 cores) and cached under ``$TORCHRL_AOPS_CACHE``;
2. the snapshots written as ``torchrl.checkpoint.Checkpoint(policy=...)``
   directories, ``OUT/checkpoints/seed<r>/checkpoint-<frames>``, which
   :class:`~torchrl_aops.workflow.checkpoints.CandidateSet` discovers;
3. :class:`torchrl_aops.workflow.run.steps.SelectionRun`: FQE and fingerprints
   (cached in ``OUT/selection``), then A-OPS with real 1000-step simulator
   episodes, then ``OUT/selection/report.json`` and ``report.png``;
4. a comparison with the true values: the regret of A-OPS, of OPE alone (the
   FQE arg-max, no rollout) and of uniform rollouts at the same budget (the
   same number of real episodes spread evenly over the candidates, best mean
   return wins), written to ``OUT/main_job.json``.

A rerun with the same ``--out`` reuses the checkpoints, FQE values and
fingerprints, and runs the online part again. ``--fast`` uses the tiny test
zoo (50-step episodes, seconds).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from torchrl_aops.errors import ArgumentError

__all__ = [
    "MainJobResult",
    "ZooEnv",
    "main",
    "run_main_job",
    "uniform_baseline",
    "write_checkpoints",
]

ZOO_NAME = "cartpole_swingup"
_UNIFORM_SEED_OFFSET = 7_919_000  # uniform episodes never reuse an A-OPS episode seed
# The tiny zoo has 100 transitions: a short FQE fit keeps the test run in seconds.
_FAST_FQE = {"num_steps": 300, "min_steps": 100, "eval_every": 50}


@dataclass
class MainJobResult:
    """Outcome of :func:`run_main_job`.

    Attributes:
        summary: the content of ``OUT/main_job.json`` (candidates, choices, regrets, timings).
        report_path: the pipeline's ``report.json``.
        text: the printed table and comparison.
    """

    summary: dict[str, Any]
    report_path: Path
    text: str


@dataclass(frozen=True)
class ZooEnv:
    """Zero-argument env factory of a zoo (picklable, with a short repr for the run's config)."""

    name: str
    seed: int = 0
    max_steps: int | None = None

    def __call__(self) -> Any:
        from .zoo import make_zoo_env

        return make_zoo_env(self.name, seed=self.seed, max_steps=self.max_steps)


def _say(msg: str, t0: float) -> None:
    print(f"[{time.perf_counter() - t0:7.1f}s] {msg}", flush=True)


def write_checkpoints(zoo: Any, directory: str | os.PathLike) -> dict[str, int]:
    """Write each zoo policy as a TorchRL checkpoint, ``seed<r>/checkpoint-<frames>``.

    Checkpoints already on disk are left as they are (the candidate ids, which
    hash the weights, stay the same across reruns).

    Returns:
        Relative checkpoint path -> index of the policy in ``zoo.policies``.
    """
    from torchrl.checkpoint import Checkpoint

    root = Path(directory)
    paths: dict[str, int] = {}
    for i, (name, policy) in enumerate(zip(zoo.policy_names, zoo.policies, strict=True)):
        run, frames = name.split("_frames")
        rel = f"{run}/checkpoint-{frames}"
        target = root / rel
        if not (target / "manifest.json").is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            Checkpoint(policy=policy).save(target, metadata={"zoo_policy": name})
        paths[rel] = i
    return paths


def uniform_baseline(
    policies: Sequence[Any],
    env_factory: Callable[[], Any],
    budget: int,
    *,
    gamma: float,
    seed: int,
    max_steps: int | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[int | None, list[list[float]]]:
    """Spread `budget` real episodes evenly over the policies; the best mean return wins.

    Policies are visited in a seeded random order, round robin, so with
    `budget < K` a random subset gets one episode each.

    Returns:
        The index of the best mean return (`None` when `budget` is 0) and the
        returns of each policy.
    """
    from torchrl_aops.workflow.loop import episode_seed, run_episodes
    from torchrl_aops.workflow.rollouts import RolloutRunner

    order = torch.randperm(len(policies), generator=torch.Generator().manual_seed(seed)).tolist()
    returns: list[list[float]] = [[] for _ in policies]
    count = {"chosen": 0, "seeded": 0, "done": 0}

    def choose(pending: list[int]) -> int:
        count["chosen"] += 1
        return order[(count["chosen"] - 1) % len(order)]

    def next_seed() -> int:
        count["seeded"] += 1
        return _UNIFORM_SEED_OFFSET + episode_seed(seed, count["seeded"] - 1)

    def record(k: int, res: Any) -> None:
        returns[k].append(res.discounted_return)
        count["done"] += 1
        if log is not None and (count["done"] % 5 == 0 or count["done"] == budget):
            log(f"uniform: {count['done']}/{budget} episodes")

    with RolloutRunner(env_factory, gamma=gamma, max_steps=max_steps) as runner:
        run_episodes(
            runner, policies, budget=budget, choose=choose, next_seed=next_seed, record=record
        )
    means = [sum(r) / len(r) if r else float("-inf") for r in returns]
    best = max(range(len(means)), key=means.__getitem__) if budget else None
    return best, returns


def _reset_selection_dir(sel_dir: Path) -> None:
    """Drop a previous run's selection state but keep the FQE and fingerprint caches."""
    from torchrl_aops.workflow.rundir import RunDir

    run_dir = RunDir(sel_dir)
    keep = {run_dir.fqe_file, run_dir.fingerprint_file}
    if not run_dir.path.is_dir():
        return
    for entry in run_dir.path.iterdir():
        if entry in keep:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _fqe_seconds(timings: dict[str, float]) -> str:
    """FQE's seconds: in the foreground, or in the background beside the episodes."""
    background = timings.get("select_ope_background_s", float("nan"))
    if background == background:  # not nan: it trained beside the episodes
        return f"{background:.1f}s in the background"
    return f"{timings['select_fqe_s']:.1f}s"


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


@dataclass
class _Selection:
    """The pipeline's outcome on the zoo: its result and each candidate's zoo index."""

    result: Any
    zoo_index: list[int]


def _select(zoo: Any, ckpt_dir: Path, rel_to_zoo: dict[str, int], sel_dir: Path, *,
            env_factory: ZooEnv, cap: int | None, noise: str, budget: int, seed: int,
            workers: int, progress: bool, fast: bool,
            ope_wait: float | None = None) -> _Selection:  # fmt: skip
    """The pipeline's run, its candidates mapped back to the zoo once they are scanned."""
    from torchrl_aops.workflow.run.steps import SelectionRun

    from .zoo import make_policy

    policy_factory = functools.partial(make_policy, zoo.info["policies"][0]["config"])
    _reset_selection_dir(sel_dir)
    overrides: dict[str, Any] = {} if ope_wait is None else {"ope_wait": ope_wait}
    with SelectionRun(
        ckpt_dir,
        policy_factory=policy_factory,
        env=env_factory,
        dataset=zoo.dataset,
        budget=budget,
        out_dir=sel_dir,
        gamma=zoo.gamma,
        seed=seed,
        workers=workers,
        progress=progress,
        max_steps=cap,
        fqe=_FAST_FQE if fast else {},
        # Swingup episodes from the fixed start are near-deterministic (true-value stderr <= 0.39
        # over 5 episodes): a per-policy return noise ("pooled", "heteroscedastic") sees that.
        # With one shared noise (and the earlier FQE defaults), ten returns of 19.3 on a policy
        # FQE put at 9.2 left the posterior mean at 10.3 (the shared noise grew to explain it).
        selector={"noise": noise},
        **overrides,
    ) as run:
        run.prepare()  # the candidates, in the selector's order: map them back to the zoo
        zoo_index = [rel_to_zoo[c.path] for c in run.candidates]
        run.true_values = [float(zoo.true_values[i]) for i in zoo_index]
        return _Selection(run.offline().online().finish(), zoo_index)


def _comparison(zoo: Any, sel: _Selection, uniform_pick: int | None, budget: int) -> dict:
    """The pick, true value, regret and rank of A-OPS, OPE alone and uniform rollouts."""
    truth = [float(zoo.true_values[i]) for i in sel.zoo_index]
    best, worst = max(truth), min(truth)
    span = best - worst if best > worst else 1.0
    rows = sel.result.report["candidates"]
    ope = [r["ope"] if r["ope"] is not None else float("-inf") for r in rows]
    picks = {
        "A-OPS": sel.result.recommended_index,
        "OPE alone (FQE arg-max)": max(range(len(ope)), key=ope.__getitem__),
    }
    if uniform_pick is not None:
        picks[f"uniform rollouts ({budget})"] = uniform_pick
    return {
        name: {
            "index": i,
            "name": zoo.policy_names[sel.zoo_index[i]],
            "true_value": truth[i],
            "regret": best - truth[i],
            "normalised_regret": (best - truth[i]) / span,
            "rank": 1 + sum(v > truth[i] for v in truth),
        }
        for name, i in picks.items()
    }


def _text(zoo: Any, sel: _Selection, comparison: dict, uniform_returns: list, timings: dict) -> str:
    """The printed table of candidates and the comparison of methods."""
    result, k = sel.result, len(sel.zoo_index)
    truth = [float(zoo.true_values[i]) for i in sel.zoo_index]
    names = [zoo.policy_names[i] for i in sel.zoo_index]
    best, worst = max(truth), min(truth)
    lines = [
        "",
        f"Candidates ({k} TD3 snapshots of dm-control cartpole swingup; values are discounted "
        f"returns, gamma={zoo.gamma})",
        f"{'':2s}{'policy':20s}{'true value':>16s}{'FQE ± stderr':>17s}{'posterior':>17s}"
        f"{'A-OPS eps':>10s}{'mean ret':>9s}{'unif eps':>9s}",
    ]
    for i, r in enumerate(result.report["candidates"]):
        mark = "*" if i == result.recommended_index else " "
        lines.append(
            f"{mark} {names[i]:20s}"
            f"{truth[i]:9.2f} ± {float(zoo.true_stderr[sel.zoo_index[i]]):4.2f}"
            f"{_fmt(r['ope']):>9s} ± {_fmt(r['ope_stderr']):5s}"
            f"{r['posterior_mean']:10.2f} ± {r['posterior_std']:4.2f}"
            f"{r['num_rollouts']:10d}{_fmt(r['mean_return']):>9s}{len(uniform_returns[i]):9d}"
        )
    rec = comparison["A-OPS"]
    lines += [
        "",
        f"Choice: {rec['name']} -> {result.recommended_path}",
        f"  posterior {result.posterior_mean:.2f} ± {result.posterior_std:.2f}, "
        f"P(best) {result.probability_best:.2f}, after {result.num_rollouts} episodes",
        f"Best true value: {best:.2f} ({names[truth.index(best)]}); range {worst:.2f}..{best:.2f}",
        "",
        f"{'method':28s}{'pick':>20s}{'true value':>11s}{'regret':>8s}{'norm.':>7s}{'rank':>6s}",
    ]
    for name, c in comparison.items():
        lines.append(
            f"{name:28s}{c['name']:>20s}{c['true_value']:11.2f}{c['regret']:8.2f}"
            f"{c['normalised_regret']:7.3f}{c['rank']:4d}/{k}"
        )
    lines += [
        "",
        f"report: {result.report_path} (+ report.png)",
        f"time: {timings['total_s']:.1f}s in all (zoo {timings['zoo_s']:.1f}s, selection "
        f"{timings['select_s']:.1f}s, uniform {timings.get('uniform_s', 0.0):.1f}s)",
    ]
    return "\n".join(lines)


def _summary(zoo: Any, sel: _Selection, comparison: dict, uniform_returns: list, *,
             budget: int, seed: int, fast: bool, timings: dict) -> dict[str, Any]:  # fmt: skip
    """The content of ``OUT/main_job.json``."""
    result = sel.result
    return {
        "zoo": {"name": zoo.name, "path": str(zoo.path), "fast": bool(fast)},
        "budget": budget,
        "seed": seed,
        "candidates": [
            {
                "id": c.id,
                "name": zoo.policy_names[zi],
                "path": r["path"],
                "true_value": float(zoo.true_values[zi]),
                "true_stderr": float(zoo.true_stderr[zi]),
                "ope": r["ope"],
                "ope_stderr": r["ope_stderr"],
                "posterior_mean": r["posterior_mean"],
                "posterior_std": r["posterior_std"],
                "num_rollouts": r["num_rollouts"],
                "uniform_returns": uniform_returns[i],
            }
            for i, (c, zi, r) in enumerate(
                zip(result.candidates, sel.zoo_index, result.report["candidates"], strict=True)
            )
        ],
        "comparison": comparison,
        "report": str(result.report_path),
        "timings": timings,
    }


def run_main_job(
    *,
    noise: str = "pooled",
    budget: int = 12,
    out: str | os.PathLike = "aops_main_job",
    seed: int = 0,
    fast: bool = False,
    zoo_dir: str | os.PathLike | None = None,
    workers: int = 1,
    progress: bool = True,
    uniform: bool = True,
    ope_wait: float | None = None,
) -> MainJobResult:
    """Build or load the zoo, run the pipeline on its checkpoints, compare with the truth.

    Keyword Args:
        noise: the selector's return-noise model: `"pooled"` (the package default),
            `"heteroscedastic"` or `"homoscedastic"`.
        budget: online episodes of A-OPS (and of the uniform baseline).
        out: output directory (checkpoints, selection state and report, summary).
        seed: seed of the selection (FQE, fingerprints, episodes, uniform order).
        fast: use the tiny test zoo.
        zoo_dir: where the zoo is cached; default ``$TORCHRL_AOPS_CACHE/zoo/...``.
        workers: parallel episodes of A-OPS.
        progress: show the pipeline's progress bars (rich, on stderr).
        uniform: also run the uniform-rollouts baseline (`budget` more episodes).
        ope_wait: the run's `ope_wait` (:class:`~torchrl_aops.workflow.settings.RunOptions`;
            `None`: its default).

    Returns:
        A :class:`MainJobResult`.
    """
    from .zoo import get_zoo

    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ArgumentError(f"Expected `budget` to be a positive int, got {budget!r}.")
    t0 = time.perf_counter()
    say = functools.partial(_say, t0=t0)
    timings: dict[str, float] = {}
    out_dir = Path(out).expanduser().absolute()
    out_dir.mkdir(parents=True, exist_ok=True)

    say(f"zoo {ZOO_NAME!r}{' (fast)' if fast else ''}: loading, or building on first run")
    zoo = get_zoo(ZOO_NAME, zoo_dir, fast=fast, log=say, progress=progress)
    timings["zoo_s"] = time.perf_counter() - t0
    k = len(zoo.policies)
    say(
        f"zoo: {k} policies, {len(zoo.dataset)} offline transitions, true values "
        f"{float(zoo.true_values.min()):.2f}..{float(zoo.true_values.max()):.2f} ({zoo.path})"
    )

    t = time.perf_counter()
    ckpt_dir = out_dir / "checkpoints"
    rel_to_zoo = write_checkpoints(zoo, ckpt_dir)
    timings["checkpoints_s"] = time.perf_counter() - t
    say(f"checkpoints: {k} torchrl checkpoints in {ckpt_dir}")

    cap = zoo.info.get("train_config", {}).get("max_steps")
    task_steps = 1000  # dm-control swingup episodes end (truncated) after 1000 steps
    env_factory = ZooEnv(ZOO_NAME, seed=seed, max_steps=None if cap == task_steps else cap)
    sel_dir = out_dir / "selection"
    say(f"select_checkpoints: FQE + fingerprints (cached in {sel_dir}), then {budget} episodes")
    t = time.perf_counter()
    sel = _select(zoo, ckpt_dir, rel_to_zoo, sel_dir, env_factory=env_factory, cap=cap,
                  noise=noise, budget=budget, seed=seed, workers=workers, progress=progress,
                  fast=fast, ope_wait=ope_wait)  # fmt: skip
    timings["select_s"] = time.perf_counter() - t
    for key in ("fqe_s", "fingerprint_s", "rollouts_s", "first_episode_s", "ope_background_s"):
        timings[f"select_{key}"] = float(sel.result.timings.get(key, float("nan")))
    say(
        f"select_checkpoints: done in {timings['select_s']:.1f}s (FQE "
        f"{_fqe_seconds(timings)}, fingerprints {timings['select_fingerprint_s']:.1f}s, "
        f"rollouts {timings['select_rollouts_s']:.1f}s, first episode after "
        f"{timings['select_first_episode_s']:.1f}s)"
    )

    uniform_pick: int | None = None
    uniform_returns: list[list[float]] = [[] for _ in sel.zoo_index]
    if uniform:
        t = time.perf_counter()
        say(f"uniform baseline: {budget} real episodes spread over {k} candidates")
        policies = [zoo.policies[i] for i in sel.zoo_index]
        uniform_pick, uniform_returns = uniform_baseline(
            policies, env_factory, budget, gamma=zoo.gamma, seed=seed, max_steps=cap, log=say
        )
        timings["uniform_s"] = time.perf_counter() - t
    comparison = _comparison(zoo, sel, uniform_pick, budget)
    timings["total_s"] = time.perf_counter() - t0
    text = _text(zoo, sel, comparison, uniform_returns, timings)
    summary = _summary(zoo, sel, comparison, uniform_returns, budget=budget, seed=seed,
                       fast=fast, timings=timings)  # fmt: skip
    (out_dir / "main_job.json").write_text(json.dumps(summary, indent=1) + "\n")
    return MainJobResult(summary=summary, report_path=sel.result.report_path, text=text)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; see the module docstring."""
    from torchrl_aops.workflow.cli import quiet_host_logs

    p = argparse.ArgumentParser(
        prog="python -m torchrl_aops.integrations.main_job",
        description="A-OPS end to end on the cartpole swingup policy zoo (no user data needed).",
    )
    p.add_argument(
        "--budget",
        type=int,
        default=12,
        help="online episodes (default 12, half the 24 candidates: where choosing matters)",
    )
    p.add_argument("--out", default="aops_main_job", help="output directory")
    p.add_argument("--seed", type=int, default=0, help="selection seed")
    p.add_argument(
        "--noise",
        default="pooled",
        choices=["pooled", "heteroscedastic", "homoscedastic"],
        help="return-noise model of the GP (default: pooled, the package default)",
    )
    p.add_argument("--fast", action="store_true", help="tiny zoo and 50-step episodes (tests)")
    p.add_argument("--zoo-dir", default=None, help="zoo directory (default: the cache)")
    p.add_argument("--workers", type=int, default=1, help="parallel A-OPS episodes")
    p.add_argument("--no-uniform", action="store_true", help="skip the uniform baseline")
    p.add_argument(
        "--ope-wait",
        type=float,
        default=None,
        help="share of the budget that may run before the off-policy estimates arrive "
        "(default: select's)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: torch's, one per core; batched FQE uses them all)",
    )
    p.add_argument(
        "--verbose", action="store_true", help="also the libraries' INFO lines (torchrl's)"
    )
    args = p.parse_args(argv)
    # torchrl's INFO lines (in colour, on stdout) only with --verbose; the glfw warning of a
    # machine without a display never (nothing is rendered).
    quiet_host_logs(args.verbose)
    if args.budget < 1:
        p.error(f"--budget must be a positive integer, got {args.budget}")
    if args.threads is not None:
        if args.threads < 1:
            p.error(f"--threads must be a positive integer, got {args.threads}")
        torch.set_num_threads(args.threads)
    result = run_main_job(
        noise=args.noise,
        budget=args.budget,
        out=args.out,
        seed=args.seed,
        fast=args.fast,
        zoo_dir=args.zoo_dir,
        workers=args.workers,
        progress=not args.no_progress,
        uniform=not args.no_uniform,
        ope_wait=args.ope_wait,
    )
    print(result.text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
