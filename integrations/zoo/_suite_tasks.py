"""The suite's tasks: each task's settings and budget, and which tasks choose the defaults.

Private helpers of :mod:`torchrl_aops.integrations.zoo.suite` (which exports
:class:`SuiteTask`, :data:`SUITE`, :data:`CHOOSING_SET` and :data:`HELD_OUT`): the table
of tasks, a task by name (full or ``fast``), and the settings a zoo records of its task.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from torchrl_aops.errors import ArgumentError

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
