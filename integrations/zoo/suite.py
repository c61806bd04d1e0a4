"""A suite of offline-trained zoos: one fixed dataset per task, candidates trained only on it.

Each task's zoo is made the way a user makes theirs, and the way
:mod:`~torchrl_aops.integrations.zoo.offline` makes the cartpole swingup one:

- **behaviour**: a short online run on the task (TD3, :class:`torchrl.objectives.TD3Loss`,
  for dm-control; double DQN for gymnasium) gives snapshots; the best of them
  (by a few paired episodes) is the *good* policy, the one nearest
  ``min + poor_quantile * (max - min)`` the *poor* one;
- **dataset**: ``dataset_episodes`` episodes on the raw simulator, each the
  good policy's with probability ``good_fraction`` and the poor one's
  otherwise, with action noise (Gaussian for dm-control, epsilon-greedy for
  gymnasium);
- **candidates**, trained one after the other in one process on that dataset
  with TorchRL's losses, each checkpointed at ``steps`` as a
  ``torchrl.checkpoint.Checkpoint(policy=actor)``: continuous actions,
  :class:`torchrl.objectives.TD3BCLoss` across its ``alpha``,
  :class:`torchrl.objectives.IQLLoss`, :class:`torchrl.objectives.CQLLoss`
  and behaviour cloning; discrete actions, behaviour cloning (cross-entropy),
  offline double DQN (:class:`torchrl.objectives.DQNLoss`) and discrete CQL
  (DQNLoss plus the CQL term; TorchRL 0.15's ``DiscreteCQLLoss`` ignores its
  target network);
- **true values**: discounted returns (``gamma=0.99``) of paired fixed-seed
  episodes on the raw simulator (episode ``e`` of every candidate from the
  same seed), every candidate's episodes stepped in lockstep with one batched
  policy call per candidate per step; every per-episode return is stored. 30
  episodes, then rounds of 30 more until the best is 2 paired standard errors
  above the second (:func:`best_minus_second_z`) or 180 have run.

:data:`SUITE` lists the tasks; ``fast=True`` gives each a tiny version (seconds)
for tests. A zoo is cached under ``$TORCHRL_AOPS_CACHE/zoo/suite_<task>``
(``suite_<task>_fast``) and rebuilt when its task's settings change. The
``"cartpole_swingup"`` entry of the suite is the noisy offline zoo of
:mod:`~torchrl_aops.integrations.zoo.offline` (``variant="noisy"``, where the
trust models were chosen; :func:`get_suite_zoo` loads it from there). Requires the ``envs`` extra.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ._suite_build import _behaviours, _policy_config, _sim_factory, _train
from ._suite_tasks import (
    _OFFLINE_CARTPOLE,
    CHOOSING_SET,
    HELD_OUT,
    SUITE,
    SuiteTask,
    _config,
    _task,
)
from ._tasks import collect_episodes, paired_returns
from ._training import summarise
from .offline import (
    NOISY_OFFLINE_ZOO_NAME,
    get_offline_zoo,
    load_checkpoint_zoo,
    offline_candidates,
    true_values_payload,
    write_offline_zoo,
)
from .snapshots import (
    GAMMA,
    Zoo,
    default_zoo_dir,
    make_named_env,
    write_zoo_dir,
    zoo_cache_dir,
)
from .versions import cache_is_current, installed_versions

__all__ = [
    "CHOOSING_SET",
    "HELD_OUT",
    "SUITE",
    "SuiteTask",
    "best_minus_second_z",
    "build_suite_zoo",
    "get_suite_zoo",
    "load_suite_zoo",
    "resolve_true_values",
    "suite_zoo_dir",
    "truth_hardness",
]

_FORMAT_VERSION = 1


def suite_zoo_dir(name: str, *, fast: bool = False) -> Path:
    """Cache directory of a suite zoo: ``$TORCHRL_AOPS_CACHE/zoo/suite_<name>[_fast]``
    (cartpole_swingup: the noisy offline zoo's own, ``cartpole_swingup_offline_noisy``)."""
    if name == _OFFLINE_CARTPOLE and not fast:
        return default_zoo_dir(NOISY_OFFLINE_ZOO_NAME)
    if name != _OFFLINE_CARTPOLE:
        _task(name, fast)
    return zoo_cache_dir() / f"suite_{name}{'_fast' if fast else ''}"


def truth_hardness(returns: np.ndarray) -> dict[str, float]:
    """What the true values alone say about a zoo's difficulty, from its `(K, E)` returns.

    The gap (best minus worst true value), how many candidates lie within 10% of the gap from
    the best, the best minus the second and how many paired standard errors it is from 0
    (:func:`best_minus_second_z`), and one episode's return sd (median over the candidates,
    the best's, and the mean over the best three, the candidates that decide the regret)
    against the gap.

    Examples:
        >>> h = truth_hardness(np.array([[1.0, 3.0], [0.0, 0.0], [1.9, 2.1]]))
        >>> h["gap"], h["within_10pct"], round(h["best_minus_second"], 3)
        (2.0, 2, 0.0)
    """
    truth = returns.mean(1)
    gap = float(truth.max() - truth.min())
    top = np.sort(truth)[::-1]
    sd = returns.std(1, ddof=1) if returns.shape[1] > 1 else np.zeros(len(truth))
    return {
        "K": int(len(truth)),
        "gap": gap,
        "within_10pct": int((truth >= truth.max() - 0.1 * gap).sum()),
        "best_minus_second": float(top[0] - top[1]) if len(top) > 1 else 0.0,
        "return_sd_median": float(np.median(sd)),
        "return_sd_best": float(sd[int(np.argmax(truth))]),
        "return_sd_top3": float(sd[np.argsort(-truth, kind="stable")[:3]].mean()),
        "sd_over_gap": float(np.median(sd) / gap) if gap > 0 else float("inf"),
        "best_minus_second_z": best_minus_second_z(returns),
    }


def build_suite_zoo(
    name: str,
    out_dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    log: Callable[[str], None] | None = None,
) -> Zoo:
    """Train the behaviour, collect the dataset, train the sweep, measure paired true values.

    Args:
        name: a task of :data:`SUITE` (the suite's cartpole_swingup zoo is built by
            :func:`~torchrl_aops.integrations.zoo.offline.build_offline_zoo`).
        out_dir: where to write the zoo; default :func:`suite_zoo_dir`. An existing
            zoo there is replaced; the write is atomic.
        seed: seeds the online run, the dataset, the offline runs and the episodes.
        fast: the task's tiny version (:meth:`SuiteTask.fast`), seconds, for tests.
        log: optional callback receiving one line per phase, with its time.

    Returns:
        The built zoo, loaded back (``episode_returns`` are the paired returns).
    """
    task = _task(name, fast)
    out = Path(out_dir) if out_dir is not None else suite_zoo_dir(name, fast=fast)
    zoo_name = f"suite_{name}"
    say = (lambda m: log(f"{zoo_name}: {m}")) if log else (lambda m: None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    probe = make_named_env(task.env, max_steps=task.max_steps)
    pconfig = _policy_config(task, probe)
    probe.close()
    behaviours, behaviour = _behaviours(task, pconfig, seed, say)
    timings["behaviour_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    dataset = collect_episodes(
        _sim_factory(task),
        behaviours,
        episodes=task.dataset_episodes,
        max_steps=task.max_steps,
        seed=seed + 100,
        weights=[task.good_fraction, 1.0 - task.good_fraction],
        discrete=task.discrete,
    )
    timings["dataset_s"] = time.perf_counter() - t
    data = dataset[:]
    say(
        f"dataset of {len(dataset)} transitions in {timings['dataset_s']:.1f}s "
        f"(mean reward {float(data.get(('next', 'reward')).mean()):.3f})"
    )

    t = time.perf_counter()
    runs = _train(data, task, pconfig, seed, log or (lambda m: None), zoo_name)
    timings["train_s"] = time.perf_counter() - t
    entries, policies = offline_candidates(runs, pconfig)
    say(f"{len(policies)} candidates trained in {timings['train_s']:.1f}s")

    returns = _measure(task, policies, seed, say, timings)
    meta = {
        "format_version": _FORMAT_VERSION,
        "name": zoo_name,
        "env": task.env,
        "gamma": GAMMA,
        "seed": seed,
        "fast": bool(fast),
        "build_config": _config(task),
        "train_config": {"max_steps": task.max_steps},
        "behaviour": behaviour,
        "hardness": truth_hardness(returns),
        "dataset": {"dir": "dataset", "size": len(dataset)},
        "policies": entries,
        "timings": timings,
        "versions": installed_versions(),
    }
    seeds = _paired_seeds(seed, returns.shape[1])
    write_zoo_dir(out, lambda tmp: write_offline_zoo(tmp, meta, dataset, policies, returns, seeds,
                                                     started=t0))  # fmt: skip
    say(f"saved to {out} ({timings['total_s']:.1f}s in all: " + ", ".join(
        f"{k} {v:.1f}s" for k, v in timings.items() if k != "total_s") + ")")  # fmt: skip
    return load_suite_zoo(name, out)


_EPISODE_SEEDS = 10_000  # true-value episode `e` of every candidate: seed + 10_000 + e


def _paired_seeds(seed: int, episodes: int) -> list[int]:
    """The seed of each true-value episode (episode `e` of every candidate)."""
    return [seed + _EPISODE_SEEDS + e for e in range(episodes)]


def _measure(
    task, policies, seed, say, timings, returns: np.ndarray | None = None, key="true_values_s"
) -> np.ndarray:
    """Paired returns `(K, E)`: `eval_episodes` of them, then rounds of as many more until the
    best is resolved from the second (`resolve_z`) or `max_eval_episodes`; given `returns`
    (the first episodes, measured earlier), it goes on from them. Episode `e` of every
    candidate is seeded `seed + 10_000 + e` whichever round measures it, so going on from
    `returns` gives what one measurement of all the episodes gives."""
    t = time.perf_counter()
    parts = [] if returns is None else [returns]
    done = 0 if returns is None else returns.shape[1]
    target = max(done, min(task.eval_episodes, task.max_eval_episodes))
    while True:
        if target > done:
            start = done

            def progress(n: int, start=start, target=target) -> None:
                say(f"true values: {start + n}/{target} paired episodes, "
                    f"{time.perf_counter() - t:.0f}s")  # fmt: skip

            parts.append(paired_returns(_sim_factory(task), policies, episodes=target - start,
                                        max_steps=task.max_steps, gamma=GAMMA,
                                        seed=seed + _EPISODE_SEEDS + start,
                                        chunk=task.eval_chunk,
                                        on_chunk=progress))  # fmt: skip
            done = target
        returns = np.concatenate(parts, axis=1)
        z = best_minus_second_z(returns)
        if z >= task.resolve_z or done >= task.max_eval_episodes:
            break
        target = min(done + task.eval_episodes, task.max_eval_episodes)
        say(f"best - second is {z:.2f} paired s.e. from 0 after {done} episodes: measuring "
            f"{target - done} more")  # fmt: skip
    timings[key] = time.perf_counter() - t
    mean, se = summarise(returns)
    say(
        f"true values of {len(policies)} candidates from {done} paired episodes in "
        f"{timings[key]:.1f}s (range {min(mean):.2f}..{max(mean):.2f}, max stderr "
        f"{max(se):.3f}; best - second {z:.2f} paired s.e. from 0)"
    )
    return returns


def best_minus_second_z(returns: np.ndarray) -> float:
    """How many paired standard errors the best true value lies above the second.

    `returns` is `(K, E)` with episode `e` of every candidate from the same seed, so the
    standard error is that of the per-episode differences (the seeds' own spread cancels);
    `inf` where those differences do not vary and the best is above the second.

    Examples:
        >>> r = np.array([[10.0, 20.0, 30.0, 44.0], [9.0, 19.0, 31.0, 41.0], [0.0, 0.0, 0.0, 0.0]])
        >>> round(best_minus_second_z(r), 3)  # differences 1, 1, -1, 3: mean 1, s.e. 0.816
        1.225
    """
    truth = returns.mean(1)
    if len(truth) < 2 or returns.shape[1] < 2:
        return 0.0
    first, second = np.argsort(-truth, kind="stable")[:2]
    diff = returns[first] - returns[second]
    gap = float(truth[first] - truth[second])
    se = float(diff.std(ddof=1)) / np.sqrt(len(diff))
    if se > 0:
        return float(gap / se)
    return float("inf") if gap > 0 else 0.0


def load_suite_zoo(name: str, dir: str | os.PathLike | None = None, *, fast: bool = False) -> Zoo:
    """Load a suite zoo saved by :func:`build_suite_zoo` (only each checkpoint's ``policy``).

    Raises:
        FileNotFoundError: no zoo at ``dir`` (build it with :func:`build_suite_zoo`).
        ValueError: the zoo at ``dir`` is another zoo or another format.
    """
    _task(name, fast)
    path = Path(dir) if dir is not None else suite_zoo_dir(name, fast=fast)
    return load_checkpoint_zoo(path, f"suite_{name}", _FORMAT_VERSION, "build_suite_zoo()")


def get_suite_zoo(
    name: str,
    dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    rebuild: bool = False,
    log: Callable[[str], None] | None = None,
) -> Zoo:
    """Load a suite zoo from ``dir`` (default cache), building it first if it is missing.

    A cached zoo built with another seed or other task settings, or with other versions of
    the simulator, dm-control, gymnasium or torch, is rebuilt, the reason said through `log`
    (else warned). ``"cartpole_swingup"`` is the noisy offline zoo
    (``get_offline_zoo(variant="noisy")``).
    """
    if name == _OFFLINE_CARTPOLE:
        path = dir if dir is not None else suite_zoo_dir(name, fast=fast)
        return get_offline_zoo(
            path, seed=seed, fast=fast, variant="noisy", rebuild=rebuild, log=log
        )
    task = _task(name, fast)
    path = Path(dir) if dir is not None else suite_zoo_dir(name, fast=fast)
    if not rebuild and (path / "zoo.json").is_file():
        zoo = load_suite_zoo(name, path, fast=fast)
        same = zoo.info.get("build_config") == _config(task)
        usable = zoo.info.get("seed") == seed and (same or _only_truth_rule_differs(zoo, task))
        if usable and cache_is_current(path, zoo.info, what=f"suite_{name}", log=log):
            return zoo if same else resolve_true_values(name, path, fast=fast, log=log)
    return build_suite_zoo(name, path, seed=seed, fast=fast, log=log)


# The settings of the true-value rule (added after the first zoos were built).
_TRUTH_RULE = ("max_eval_episodes", "resolve_z")


def _only_truth_rule_differs(zoo: Zoo, task: SuiteTask) -> bool:
    built = dict(zoo.info.get("build_config") or {})
    now = _config(task)
    if any(k not in now for k in built):
        return False
    same = {k: v for k, v in now.items() if k not in _TRUTH_RULE}
    return {k: v for k, v in built.items() if k not in _TRUTH_RULE} == same


def resolve_true_values(
    name: str,
    dir: str | os.PathLike | None = None,
    *,
    fast: bool = False,
    log: Callable[[str], None] | None = None,
) -> Zoo:
    """Bring a zoo's true values up to the task's rule (`resolve_z`, `max_eval_episodes`).

    A zoo built before the rule (30 paired episodes, whatever they resolved) goes on from its
    stored episodes with the next seeds, as :func:`build_suite_zoo` would have measured them,
    and its `true_values.json` and `zoo.json` are rewritten (the time taken is recorded as
    `timings["true_values_more_s"]`; `total_s`, the build's own time, is kept). Its dataset
    and checkpoints are not touched, so estimates cached for them stay valid.
    """
    task = _task(name, fast)
    path = Path(dir) if dir is not None else suite_zoo_dir(name, fast=fast)
    zoo = load_suite_zoo(name, path, fast=fast)
    zoo_name = f"suite_{name}"
    say = (lambda m: log(f"{zoo_name}: {m}")) if log else (lambda m: None)
    meta = json.loads((path / "zoo.json").read_text())
    # load_suite_zoo (load_checkpoint_zoo) reads the paired returns of every candidate.
    assert zoo.episode_returns is not None, "a suite zoo holds its paired episode returns"
    old = zoo.episode_returns.numpy()
    timings = dict(meta["timings"])
    returns = _measure(
        task, zoo.policies, meta["seed"], say, timings, returns=old, key="true_values_more_s"
    )
    tv = true_values_payload(meta["gamma"], zoo.policy_names, returns,
                             _paired_seeds(meta["seed"], returns.shape[1]))  # fmt: skip
    meta.update(build_config=_config(task), hardness=truth_hardness(returns), timings=timings)
    # true_values.json first: a kill before zoo.json leaves a zoo whose config still asks for
    # this step (or a rebuild), never new settings over old values.
    for file, payload in (("true_values.json", tv), ("zoo.json", meta)):
        tmp = path / f".{file}.tmp"
        tmp.write_text(json.dumps(payload, indent=2))
        os.replace(tmp, path / file)
    return load_suite_zoo(name, path, fast=fast)
