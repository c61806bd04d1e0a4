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

import functools
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_aops.errors import ArgumentError

from ._offline_training import train_bc_discrete, train_dqn_offline
from ._tasks import DmcSim, GymSim, collect_episodes, paired_returns
from ._training import TrainConfig, summarise, train_dqn, train_td3
from .offline import (
    NOISY_OFFLINE_ZOO_NAME,
    get_offline_zoo,
    load_checkpoint_zoo,
    offline_candidates,
    run_plan,
    train_sweep,
    true_values_payload,
    write_offline_zoo,
)
from .snapshots import (
    GAMMA,
    Zoo,
    default_zoo_dir,
    make_named_env,
    make_policy,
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
_OFFLINE_CARTPOLE = "cartpole_swingup"


@dataclass(frozen=True)
class SuiteTask:
    """One task of the suite and the budget of its zoo.

    Attributes:
        env: the task by name (``"dm_control:walker/stand"``,
            ``"gymnasium:CartPole-v1"``; :func:`torchrl_aops.integrations.envs.build_env`).
        max_steps: episode cap of the behaviour runs, the dataset and the
            true-value episodes (shorter than the task's own 1000 steps where
            the CPU asks for it: ``0.99**250 < 0.1``, little discounted return is lost).
        online_frames: env steps of the online run that gives the behaviour's snapshots.
        snapshot_every: frames between its snapshots.
        dataset_episodes: behaviour episodes in the dataset.
        good_fraction: probability that a dataset episode is the good policy's.
        poor_quantile: where the poor snapshot sits between the worst and the best.
        behaviour_noise: Gaussian action sd (continuous) or epsilon (discrete) of both
            behaviours.
        action_noise: the task's own noise, in the dataset and in the true-value
            episodes alike: actuator noise sd (dm-control) or the probability
            that the env executes a random action (gymnasium); 0: none.
        hidden: hidden sizes of every actor, critic and Q-net.
        steps: gradient steps at which each offline run is checkpointed.
        td3bc_alphas: one TD3+BC run per weight of its Q term (continuous).
        iql: one IQL run per `(expectile, temperature)` (continuous).
        cql: one CQL run per conservative weight (continuous: ``min_q_weight``;
            discrete: the CQL term's weight, 0 being plain offline DQN).
        bc: whether to add a behaviour-cloning run.
        batch_size: transitions per gradient step.
        lr: Adam learning rate of the offline runs.
        eval_episodes: paired true-value episodes per candidate, and how many more each
            round adds while the best is not resolved from the second.
        max_eval_episodes: the most paired episodes per candidate.
        resolve_z: the true values are measured until the best minus the second true value
            is at least this many paired standard errors from 0
            (:func:`best_minus_second_z`), or `max_eval_episodes` are reached.
        eval_chunk: episodes per candidate simulated at once (memory: each
            dm-control simulator holds ~12 MB).
        fast_overrides: settings of :meth:`fast`'s tiny version that differ from
            the common tiny budget (not part of this task's own settings).
    """

    env: str
    max_steps: int = 250
    online_frames: int = 20_000
    snapshot_every: int = 2_500
    dataset_episodes: int = 40
    good_fraction: float = 0.5
    poor_quantile: float = 0.3
    behaviour_noise: float = 0.3
    action_noise: float = 0.0
    hidden: tuple[int, ...] = (64, 64)
    steps: tuple[int, ...] = (500, 1000, 2000)
    td3bc_alphas: tuple[float, ...] = (1.0, 2.5, 10.0, 100.0, 1000.0)
    iql: tuple[tuple[float, float], ...] = ((0.7, 3.0),)
    cql: tuple[float, ...] = (1.0,)
    bc: bool = True
    batch_size: int = 256
    lr: float = 3e-4
    eval_episodes: int = 30
    max_eval_episodes: int = 180
    resolve_z: float = 2.0
    eval_chunk: int = 3
    fast_overrides: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def discrete(self) -> bool:
        return self.env.startswith(("gymnasium:", "gym:"))

    def fast(self) -> SuiteTask:
        """The tiny version of this task (seconds, a handful of candidates) for tests."""
        tiny = {
            "max_steps": 30,
            "online_frames": 200,
            "snapshot_every": 100,
            "dataset_episodes": 3,
            "hidden": (16, 16),
            "steps": (10, 20),
            "td3bc_alphas": (2.5,),
            "iql": (),
            "cql": (1.0,),
            "batch_size": 32,
            "lr": 1e-3,
            "eval_episodes": 2,
        }
        small = replace(self, **{**tiny, **self.fast_overrides})
        if "max_eval_episodes" in self.fast_overrides:
            return small
        return replace(small, max_eval_episodes=small.eval_episodes)  # no rounds: seconds


# Budgets for 2 shared CPU cores: 250-step episodes, 24 candidates (CartPole: 15), 30 to 180
# paired episodes.
SUITE: dict[str, SuiteTask] = {
    "reacher_easy": SuiteTask("dm_control:reacher/easy", online_frames=20_000),
    "finger_spin": SuiteTask("dm_control:finger/spin", online_frames=20_000),
    "walker_stand": SuiteTask("dm_control:walker/stand", online_frames=20_000),
    "cheetah_run": SuiteTask("dm_control:cheetah/run", online_frames=20_000),
    # 200-step CartPole with slippery controls (a random action 10% of the time), so
    # that a return varies between episodes and the best is not every trained policy.
    "cartpole_v1": SuiteTask(
        "gymnasium:CartPole-v1",
        max_steps=200,
        online_frames=20_000,
        snapshot_every=2_000,
        dataset_episodes=60,
        behaviour_noise=0.2,
        action_noise=0.1,
        td3bc_alphas=(),
        iql=(),
        cql=(0.0, 0.5, 2.0, 8.0),
        # the tiny version: enough steps and step size for its candidates to differ
        fast_overrides={
            "cql": (0.0, 1.0),
            "max_steps": 100,
            "eval_episodes": 4,
            "behaviour_noise": 0.5,
            "dataset_episodes": 6,
            "steps": (50, 300),
            "lr": 1e-2,
            "online_frames": 600,
        },
    ),
}
# The tasks the defaults are chosen on, fixed before any full zoo was built or looked at:
# cartpole_swingup (where every default was chosen so far) and walker_stand (6 action
# dimensions, contacts, a dense reward). Every other task is held out.
CHOOSING_SET: tuple[str, ...] = (_OFFLINE_CARTPOLE, "walker_stand")
HELD_OUT: tuple[str, ...] = ("reacher_easy", "finger_spin", "cheetah_run", "cartpole_v1")


def _task(name: str, fast: bool) -> SuiteTask:
    if name not in SUITE:
        raise ArgumentError(
            f"Expected a suite task in {(*SUITE, _OFFLINE_CARTPOLE)}, got {name!r}; "
            "the suite's tasks are listed in torchrl_aops.integrations.zoo.suite.SUITE."
        )
    return SUITE[name].fast() if fast else SUITE[name]


def _config(task: SuiteTask) -> dict[str, Any]:
    cfg = asdict(task)
    cfg.pop("fast_overrides")  # how the tiny version differs: not a setting of this one
    return json.loads(json.dumps(cfg))


def suite_zoo_dir(name: str, *, fast: bool = False) -> Path:
    """Cache directory of a suite zoo: ``$TORCHRL_AOPS_CACHE/zoo/suite_<name>[_fast]``
    (cartpole_swingup: the noisy offline zoo's own, ``cartpole_swingup_offline_noisy``)."""
    if name == _OFFLINE_CARTPOLE and not fast:
        return default_zoo_dir(NOISY_OFFLINE_ZOO_NAME)
    if name != _OFFLINE_CARTPOLE:
        _task(name, fast)
    return zoo_cache_dir() / f"suite_{name}{'_fast' if fast else ''}"


def _sim_factory(task: SuiteTask) -> Callable[[int], Any]:
    from ..envs import parse_env_name

    lib, args = parse_env_name(task.env)
    if lib == "gymnasium":
        return functools.partial(GymSim, args[0], action_flip=task.action_noise)
    domain, dmc_task = args  # dm_control: `(domain, task)`
    return functools.partial(DmcSim, domain, dmc_task, action_noise=task.action_noise)


def _policy_config(task: SuiteTask, env) -> dict[str, Any]:
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    if task.discrete:
        n = int(env.action_spec.space.n)
        return {"type": "dqn_qvalue", "obs_dim": obs_dim, "n_actions": n, "hidden": [*task.hidden]}
    a = int(env.action_spec.shape[-1])
    return {"type": "td3_actor", "obs_dim": obs_dim, "action_dim": a, "hidden": [*task.hidden]}


def _online_snapshots(task: SuiteTask, pconfig: dict, seed: int) -> list[tuple[int, dict]]:
    """The short online run whose snapshots become the behaviour (frame 0 included)."""
    from torchrl.modules import MLP, ValueOperator

    fpb = min(500 if not task.discrete else 100, task.snapshot_every)
    cfg = TrainConfig(
        seeds=1,
        total_frames=task.online_frames,
        init_random_frames=max(fpb, task.online_frames // 10),
        frames_per_batch=fpb,
        updates_per_batch=fpb // 2,
        snapshot_every=task.snapshot_every,
        batch_size=256 if task.online_frames > 1000 else 32,
        lr=1e-3,
        hidden=task.hidden,
        max_steps=task.max_steps,
        dataset_episodes=0,
        eval_episodes=0,
    )
    env_fn = lambda: make_named_env(task.env, seed=seed, max_steps=task.max_steps)  # noqa: E731
    actor = lambda: make_policy(pconfig)  # noqa: E731
    if task.discrete:
        return train_dqn(env_fn, actor, cfg, seed=seed)
    d_in = pconfig["obs_dim"] + pconfig["action_dim"]
    qnet = lambda: ValueOperator(  # noqa: E731
        MLP(in_features=d_in, out_features=1, num_cells=list(task.hidden)),
        in_keys=["observation", "action"],
    )
    return train_td3(env_fn, actor, qnet, cfg, seed=seed)


def _noisy(policy, task: SuiteTask, n_actions: int | None, gen: torch.Generator):
    sigma = task.behaviour_noise

    def act(td: TensorDictBase) -> TensorDictBase:
        a = policy(td).get("action")
        if n_actions is None:
            return td.set("action", (a + sigma * torch.randn(a.shape, generator=gen)).clamp(-1, 1))
        flip = torch.rand(a.shape, generator=gen) < sigma
        return td.set(
            "action", torch.where(flip, torch.randint(n_actions, a.shape, generator=gen), a)
        )

    return act


def _behaviours(task: SuiteTask, pconfig: dict, seed: int, say) -> tuple[list, dict[str, Any]]:
    """The good and the poor noisy behaviour from a short online run, and their description."""
    t = time.perf_counter()
    snaps = _online_snapshots(task, pconfig, seed)
    policies = []
    for _, state in snaps:
        p = make_policy(pconfig)
        p.load_state_dict(state)
        policies.append(p.eval())
    n_eval = min(3, task.eval_episodes)
    values = paired_returns(_sim_factory(task), policies, episodes=n_eval,
                            max_steps=task.max_steps, gamma=GAMMA, seed=seed + 50_000,
                            chunk=n_eval).mean(1)  # fmt: skip
    good = int(values.argmax())
    target = values.min() + task.poor_quantile * (values.max() - values.min())
    poor = int(np.abs(values - target).argmin())
    say(
        f"online run of {task.online_frames} frames and its {len(snaps)} snapshots' values "
        f"({values.min():.2f}..{values.max():.2f}) in {time.perf_counter() - t:.1f}s"
    )
    gen = torch.Generator().manual_seed(seed + 7)
    n = pconfig.get("n_actions")
    behaviours = [_noisy(policies[good], task, n, gen), _noisy(policies[poor], task, n, gen)]
    info = {
        "online": "dqn" if task.discrete else "td3",
        "snapshot_frames": [f for f, _ in snaps],
        "snapshot_values": values.tolist(),
        "good_frames": snaps[good][0],
        "good_value": float(values[good]),
        "poor_frames": snaps[poor][0],
        "poor_value": float(values[poor]),
        "good_fraction": task.good_fraction,
        "noise": task.behaviour_noise,
    }
    return behaviours, info


def _discrete_sweep(data, task: SuiteTask, pconfig: dict, seed: int, say, name: str):
    make_qnet = lambda: make_policy(pconfig)  # noqa: E731
    common: dict[str, Any] = {"steps": task.steps, "batch_size": task.batch_size, "lr": task.lr}
    plan: list[tuple[str, str, dict[str, Any], Callable[[int], list]]] = []
    if task.bc:
        plan.append(
            ("bc", "bc", {}, lambda s: train_bc_discrete(data, make_qnet, seed=s, **common))
        )
    for w in task.cql:
        run = lambda s, w=w: train_dqn_offline(  # noqa: E731
            data, make_qnet, cql_weight=w, gamma=GAMMA, seed=s, **common
        )
        label = "dqn" if w == 0 else f"cql_weight{w:g}"
        plan.append((label, "dqn" if w == 0 else "cql", {"cql_weight": w}, run))
    return run_plan(plan, seed, say, name)


def _train(data, task: SuiteTask, pconfig: dict, seed: int, say, name: str) -> list[tuple]:
    if task.discrete:
        return _discrete_sweep(data, task, pconfig, seed, say, name)
    sweep = {"bc": task.bc, "td3bc_alphas": task.td3bc_alphas, "iql": task.iql, "cql": task.cql}
    common = {"steps": task.steps, "batch_size": task.batch_size, "lr": task.lr}
    return train_sweep(data, sweep, common, obs_dim=pconfig["obs_dim"],
                       action_dim=pconfig["action_dim"], hidden=task.hidden, seed=seed, say=say,
                       name=name)  # fmt: skip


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
