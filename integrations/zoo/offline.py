"""An offline-trained policy zoo with ground truth: where the off-policy estimate lies.

The zoos of :mod:`torchrl_aops.integrations.zoo.snapshots` hold snapshots of online
training runs, where FQE ranks the candidates well. In the setting of the
A-OPS paper the candidates are trained *offline*, on one fixed dataset, by
algorithms and hyper-parameters some of which leave the data; FQE, fitted on
the same data, then rates the drifted policies far above their worth. This
zoo (``"cartpole_swingup_offline"``) is that setting on dm-control cartpole
swingup (episodes capped at 500 steps):

- **dataset**: episodes of a mediocre behaviour policy, a per-episode mixture
  of a good and a poor snapshot of the ``"cartpole_swingup"`` zoo (built or
  loaded from the cache), each with Gaussian action noise;
- **candidates**: trained only on that dataset with TorchRL's loss modules,
  :class:`torchrl.objectives.TD3BCLoss` over a range of its weight `alpha` on
  the Q term (2.5 is the paper's; the large ones leave the data),
  :class:`torchrl.objectives.IQLLoss`, and behaviour cloning (squared error
  to the data's actions), each saved at several gradient steps as a
  ``torchrl.checkpoint.Checkpoint(policy=actor)`` directory;
- **true values**: the mean discounted return (``gamma=0.99``) over
  fixed-seed episodes on the raw simulator, *paired*: every candidate runs
  from the same initial states, and the per-episode returns are stored, so a
  benchmark can draw a candidate's episodic returns from them.

The ``"noisy"`` variant (``get_offline_zoo(variant="noisy")``, zoo
``"cartpole_swingup_offline_noisy"``) is the same sweep on a stochastic task:
the actuator adds Gaussian noise to every action (:class:`Perturbation`, in
the dataset and in the true-value episodes alike, drawn from the episode's
seed so paired episodes stay paired), with 250-step episodes. There one
episode's return varies about as much as the best candidates differ, so a
selector has to spend episodes to tell them apart. ``Zoo.make_env`` gives
dm-control's own (noise-free) task.

A zoo directory holds::

    zoo.json                            # build settings, timings, one entry per candidate
    true_values.json                    # per candidate: mean, stderr, n_episodes, returns
    dataset/                            # ReplayBuffer.dumps(): the offline transitions
    checkpoints/<run>/checkpoint-<step> # torchrl.checkpoint directories, component "policy"

Every candidate is the zoo's deterministic tanh MLP
(``make_policy({"type": "td3_actor", ...})``), so one policy factory loads
all of them through :class:`torchrl_aops.workflow.checkpoints.CandidateSet`.
It is built by :func:`get_offline_zoo` and cached under
``$TORCHRL_AOPS_CACHE/zoo/cartpole_swingup_offline``.

Requires the ``envs`` extra (``dm-control``, ``mujoco``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_aops.errors import ArgumentError

from ._offline_training import train_bc, train_cql, train_iql, train_td3bc
from ._training import Perturbation, collect_dataset_dmc, summarise, true_values_dmc
from .snapshots import (
    GAMMA,
    Zoo,
    assemble_zoo,
    default_zoo_dir,
    get_zoo,
    make_policy,
    read_zoo_meta,
    write_zoo_dir,
)
from .versions import cache_is_current, installed_versions

__all__ = [
    "NOISY_OFFLINE_ZOO_NAME",
    "OFFLINE_ZOO_NAME",
    "OfflineZooConfig",
    "OfflineZooVariant",
    "Perturbation",
    "build_offline_zoo",
    "get_offline_zoo",
    "load_offline_zoo",
]

OFFLINE_ZOO_NAME = "cartpole_swingup_offline"
NOISY_OFFLINE_ZOO_NAME = "cartpole_swingup_offline_noisy"
OfflineZooVariant = Literal["deterministic", "noisy"]
_NAMES: dict[str, str] = {"deterministic": OFFLINE_ZOO_NAME, "noisy": NOISY_OFFLINE_ZOO_NAME}
_FORMAT_VERSION = 1
_SOURCE_ZOO = "cartpole_swingup"
_EVAL_CHUNK = 5  # episodes per candidate simulated at once: 24 x 5 simulators, about 1.5 GB


@dataclass(frozen=True)
class OfflineZooConfig:
    """Budget of one offline zoo build.

    Attributes:
        max_steps: episode cap of the dataset and of the true-value episodes.
        dataset_episodes: behaviour episodes in the dataset.
        good_fraction: probability that an episode is the good snapshot's.
        poor_quantile: the poor snapshot is the source snapshot whose true
            value is nearest `min + poor_quantile * (max - min)`.
        behaviour_noise: standard deviation of the Gaussian action noise of
            both behaviours (actions clamped to `[-1, 1]`).
        hidden: hidden sizes of every actor and critic.
        steps: gradient steps at which each run is checkpointed (a candidate each).
        td3bc_alphas: one TD3+BC run per weight of its Q term.
        iql: one IQL run per `(expectile, temperature)`.
        bc: whether to add a behaviour-cloning run.
        batch_size: transitions per gradient step.
        lr: Adam learning rate.
        eval_episodes: paired true-value episodes per candidate.
        perturb: the stochastic task of the ``"noisy"`` variant (wider initial
            states, actuator noise; :class:`Perturbation`), the same in the
            dataset and in the true-value episodes; None: dm-control's own task.
    """

    max_steps: int = 500
    dataset_episodes: int = 40
    good_fraction: float = 0.5
    poor_quantile: float = 0.3
    behaviour_noise: float = 0.3
    hidden: tuple[int, ...] = (64, 64)
    steps: tuple[int, ...] = (500, 1000, 2000)
    td3bc_alphas: tuple[float, ...] = (1.0, 2.5, 10.0, 40.0, 200.0, 1000.0)
    iql: tuple[tuple[float, float], ...] = ((0.7, 3.0),)
    bc: bool = True
    batch_size: int = 256
    lr: float = 3e-4
    eval_episodes: int = 40
    perturb: Perturbation | None = None


_FAST = OfflineZooConfig(
    max_steps=50,
    dataset_episodes=4,
    hidden=(16, 16),
    steps=(20, 40),
    td3bc_alphas=(2.5, 1000.0),
    iql=(),
    batch_size=32,
    lr=1e-3,
    eval_episodes=3,
)
# The noisy variant: the same sweep on a stochastic task (actuator noise 0.5 on every action)
# whose returns vary from episode to episode about as much as the top candidates differ
# (docs/offline_zoo.md; wider initial states too made one episode's sd 4x the best-second gap
# and even an oracle could not beat uniform allocation), with 250-step episodes (0.99^250 <
# 0.1: little of the discounted return is lost) and as many transitions.
_NOISE = Perturbation(action_noise=0.5)
_CONFIGS: dict[tuple[str, bool], OfflineZooConfig] = {
    ("deterministic", False): OfflineZooConfig(),
    ("deterministic", True): _FAST,
    ("noisy", False): OfflineZooConfig(
        max_steps=250, dataset_episodes=80, eval_episodes=60, perturb=_NOISE
    ),
    ("noisy", True): replace(_FAST, perturb=_NOISE),
}


def _config(variant: str, fast: bool) -> OfflineZooConfig:
    if variant not in _NAMES:
        raise ArgumentError(f"Expected `variant` in {tuple(_NAMES)}, got {variant!r}.")
    return _CONFIGS[(variant, bool(fast))]


def _same_build(saved: dict[str, Any] | None, cfg: OfflineZooConfig) -> bool:
    """Whether a saved `build_config` is `cfg` (a zoo saved before `perturb` existed had None)."""
    if saved is None:
        return False
    return {"perturb": None, **saved} == json.loads(json.dumps(asdict(cfg)))


_POLICY_CONFIG = {"type": "td3_actor", "obs_dim": 5, "action_dim": 1}


def _policy_config(cfg: OfflineZooConfig) -> dict[str, Any]:
    return {**_POLICY_CONFIG, "hidden": list(cfg.hidden)}


def _behaviour_pair(source: Zoo, cfg: OfflineZooConfig) -> tuple[int, int]:
    """Indices of the good (best true value) and the poor snapshot of the source zoo."""
    v = source.true_values
    good = int(v.argmax())
    target = v.min() + cfg.poor_quantile * (v.max() - v.min())
    poor = int((v - target).abs().argmin())
    return good, poor


def _gaussian(policy, sigma: float, gen: torch.Generator):
    def act(td: TensorDictBase) -> TensorDictBase:
        a = policy(td).get("action")
        return td.set("action", (a + sigma * torch.randn(a.shape, generator=gen)).clamp(-1.0, 1.0))

    return act


def _train_runs(
    data: TensorDictBase, cfg: OfflineZooConfig, seed: int, say, name: str = OFFLINE_ZOO_NAME
) -> list[tuple]:
    """Every run of the cartpole sweep (see :func:`train_sweep`)."""
    sweep = {"bc": cfg.bc, "td3bc_alphas": cfg.td3bc_alphas, "iql": cfg.iql}
    common = {"steps": cfg.steps, "batch_size": cfg.batch_size, "lr": cfg.lr}
    return train_sweep(data, sweep, common, obs_dim=5, action_dim=1, hidden=cfg.hidden,
                       seed=seed, say=say, name=name)  # fmt: skip


def train_sweep(
    data: TensorDictBase,
    sweep: dict[str, Any],
    common: dict[str, Any],
    *,
    obs_dim: int,
    action_dim: int,
    hidden: tuple[int, ...],
    seed: int,
    say: Callable[[str], None],
    name: str,
) -> list[tuple]:
    """Every run of a continuous-action sweep, one after the other in this process on the one
    dataset: `(run name, loss, options, [(step, actor state)])`.

    Args:
        data: the dataset's transitions.
        sweep: ``bc`` (bool), ``td3bc_alphas``, ``iql`` (`(expectile, temperature)` pairs) and
            optionally ``cql`` (``min_q_weight`` values), in this order; run `r` is seeded
            ``seed + r``.
        common: ``steps``, ``batch_size``, ``lr`` of every run.
        obs_dim: observation size of the actors and critics.
        action_dim: action size.
        hidden: hidden sizes of every actor and critic.
        seed: the first run's seed.
        say: a one-line log.
        name: the zoo's name in the log.
    """
    actor_config = {**_POLICY_CONFIG, "obs_dim": obs_dim, "action_dim": action_dim}
    make_actor = lambda: make_policy({**actor_config, "hidden": list(hidden)})  # noqa: E731
    nets: dict[str, Any] = {"obs_dim": obs_dim, "action_dim": action_dim, "hidden": hidden}
    plan: list[tuple[str, str, dict[str, Any], Callable[[int], list]]] = []
    if sweep.get("bc"):
        plan.append(("bc", "bc", {}, lambda s: train_bc(data, make_actor, seed=s, **common)))
    for alpha in sweep.get("td3bc_alphas", ()):
        run = lambda s, a=alpha: train_td3bc(  # noqa: E731
            data, make_actor, alpha=a, gamma=GAMMA, seed=s, **nets, **common
        )
        plan.append((f"td3bc_alpha{alpha:g}", "td3bc", {"alpha": alpha}, run))
    for expectile, temperature in sweep.get("iql", ()):
        opts = {"expectile": expectile, "temperature": temperature}
        run = lambda s, o=opts: train_iql(data, gamma=GAMMA, seed=s, **o, **nets, **common)  # noqa: E731
        plan.append((f"iql_expectile{expectile:g}", "iql", opts, run))
    for weight in sweep.get("cql", ()):
        opts = {"min_q_weight": weight}
        run = lambda s, o=opts: train_cql(data, gamma=GAMMA, seed=s, **o, **nets, **common)  # noqa: E731
        plan.append((f"cql_weight{weight:g}", "cql", opts, run))
    return run_plan(plan, seed, say, name)


def run_plan(plan: list[tuple], seed: int, say: Callable[[str], None], name: str) -> list[tuple]:
    """Train each `(run, loss, options, train(seed))` of `plan`, run `r` with seed `seed + r`,
    logging each run's time; `(run, loss, options, snapshots)` each."""
    runs = []
    for r, (run, loss, options, train) in enumerate(plan):
        t = time.perf_counter()
        runs.append((run, loss, options, train(seed + r)))
        say(f"{name}: trained {run} ({r + 1}/{len(plan)}) in {time.perf_counter() - t:.1f}s")
    return runs


def build_offline_zoo(
    out_dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    variant: OfflineZooVariant = "deterministic",
    source: Zoo | None = None,
    log: Callable[[str], None] | None = None,
) -> Zoo:
    """Collect the dataset, train the sweep on it, measure paired true values, save the zoo.

    Args:
        out_dir: where to write the zoo; default
            ``default_zoo_dir("cartpole_swingup_offline")`` (``..._noisy`` for
            the noisy variant). An existing zoo
            there is replaced; the write is atomic (a temporary sibling
            directory renamed at the end).
        seed: seeds the dataset, the training runs and the evaluation episodes.
        fast: a tiny build (seconds: 6 candidates, 50-step episodes) for tests.
        variant: ``"deterministic"`` (dm-control's task, zoo
            ``"cartpole_swingup_offline"``) or ``"noisy"`` (the stochastic task
            of ``OfflineZooConfig.perturb``, zoo ``"cartpole_swingup_offline_noisy"``:
            returns vary between episodes about as much as the best candidates
            differ, so that the selection problem is not solved by one episode each).
        source: the zoo whose snapshots make the behaviour policy; default the
            cached ``"cartpole_swingup"`` zoo (built if missing), or with
            ``fast`` a tiny one built in a temporary directory.
        log: optional callback receiving one line per stage.

    Returns:
        The built :class:`~torchrl_aops.integrations.zoo.Zoo`, loaded back from
        ``out_dir`` (its ``episode_returns`` are the paired per-episode returns).
    """
    cfg = _config(variant, fast)
    zoo_name = _NAMES[variant]
    out = Path(out_dir) if out_dir is not None else default_zoo_dir(zoo_name)
    say = log or (lambda msg: None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    behaviours, behaviour = _source_behaviours(source, cfg, seed=seed, fast=fast, say=say)
    timings["source_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    dataset = collect_dataset_dmc(
        behaviours,
        episodes=cfg.dataset_episodes,
        max_steps=cfg.max_steps,
        seed=seed + 100,
        weights=[cfg.good_fraction, 1.0 - cfg.good_fraction],
        perturb=cfg.perturb,
    )
    timings["dataset_s"] = time.perf_counter() - t
    data = dataset[:]
    reward = float(data.get(("next", "reward")).mean())
    say(f"{zoo_name}: dataset of {len(dataset)} transitions in {timings['dataset_s']:.1f}s "
        f"(mean reward {reward:.3f})")  # fmt: skip

    t = time.perf_counter()
    runs = _train_runs(data, cfg, seed, say, zoo_name)
    timings["train_s"] = time.perf_counter() - t
    entries, policies = offline_candidates(runs, _policy_config(cfg))

    t = time.perf_counter()
    returns = true_values_dmc(
        policies,
        episodes=cfg.eval_episodes,
        max_steps=cfg.max_steps,
        gamma=GAMMA,
        seed=seed + 10_000,
        paired=True,
        chunk=_EVAL_CHUNK,
        perturb=cfg.perturb,
    )
    timings["true_values_s"] = time.perf_counter() - t
    mean, se = summarise(returns)
    say(
        f"{zoo_name}: true values of {len(policies)} policies in "
        f"{timings['true_values_s']:.1f}s (range {min(mean):.2f}..{max(mean):.2f}, "
        f"max stderr {max(se):.3f})"
    )
    meta = {
        "format_version": _FORMAT_VERSION,
        "name": zoo_name,
        "gamma": GAMMA,
        "seed": seed,
        "fast": bool(fast),
        "build_config": json.loads(json.dumps(asdict(cfg))),
        "train_config": {"max_steps": cfg.max_steps},
        "behaviour": behaviour,
        "dataset": {"dir": "dataset", "size": len(dataset)},
        "policies": entries,
        "timings": timings,
        "versions": installed_versions(),
    }
    seeds = [seed + 10_000 + e for e in range(cfg.eval_episodes)]
    write_zoo_dir(out, lambda tmp: write_offline_zoo(tmp, meta, dataset, policies, returns, seeds,
                                                     started=t0))  # fmt: skip
    say(f"{zoo_name}: saved to {out} ({timings['total_s']:.1f}s in all)")
    return load_offline_zoo(out, variant=variant)


def _source_behaviours(
    source: Zoo | None, cfg: OfflineZooConfig, *, seed: int, fast: bool, say
) -> tuple[list[Callable], dict[str, Any]]:
    """The good and the poor noisy behaviour from the source zoo (built or loaded if `None`),
    and their description for `zoo.json`."""
    tmp_source = None
    if source is None:
        if fast:
            tmp_source = Path(tempfile.mkdtemp(prefix=".offline-source-"))
            source = get_zoo(_SOURCE_ZOO, tmp_source, seed=seed, fast=True)
        else:
            source = get_zoo(_SOURCE_ZOO, seed=seed, log=say)
    try:
        good, poor = _behaviour_pair(source, cfg)
        gen = torch.Generator().manual_seed(seed + 7)
        behaviours = [
            _gaussian(source.policies[good], cfg.behaviour_noise, gen),
            _gaussian(source.policies[poor], cfg.behaviour_noise, gen),
        ]
        behaviour = {
            "source_zoo": source.name,
            "source_seed": source.info.get("seed"),
            "good": source.policy_names[good],
            "good_true_value": float(source.true_values[good]),
            "poor": source.policy_names[poor],
            "poor_true_value": float(source.true_values[poor]),
            "good_fraction": cfg.good_fraction,
            "noise": cfg.behaviour_noise,
            "source_max_steps": source.info.get("train_config", {}).get("max_steps"),
            "perturb": None if cfg.perturb is None else asdict(cfg.perturb),
        }
    finally:
        if tmp_source is not None:
            shutil.rmtree(tmp_source, ignore_errors=True)
    return behaviours, behaviour


def offline_candidates(
    runs: list[tuple], pconfig: dict[str, Any]
) -> tuple[list[dict[str, Any]], list[TensorDictModuleBase]]:
    """The `zoo.json` entry and the loaded (eval-mode) module of every checkpoint of `runs`."""
    entries, policies = [], []
    for run, loss, options, snaps in runs:
        for step, state in snaps:
            entries.append(
                {
                    "name": f"{run}_step{step:05d}",
                    "checkpoint": f"checkpoints/{run}/checkpoint-{step:06d}",
                    "run": run,
                    "loss": loss,
                    "options": options,
                    "step": step,
                    "config": pconfig,
                }
            )
            p = make_policy(pconfig)
            p.load_state_dict(state)
            policies.append(p.eval())
    return entries, policies


def write_offline_zoo(
    tmp: Path,
    meta: dict[str, Any],
    dataset,
    policies: list[TensorDictModuleBase],
    returns,
    paired_seeds: list[int],
    *,
    started: float,
) -> None:
    """Fill a zoo directory: the dataset, one ``torchrl.checkpoint`` per candidate, `zoo.json`
    (`meta`, its total time measured from `started`) and the paired per-episode returns."""
    from torchrl.checkpoint import Checkpoint

    dataset.dumps(tmp / "dataset")
    entries = meta["policies"]
    for entry, policy in zip(entries, policies, strict=True):
        target = tmp / entry["checkpoint"]
        target.parent.mkdir(parents=True, exist_ok=True)
        Checkpoint(policy=policy).save(target, metadata={"zoo_policy": entry["name"]})
    meta["timings"]["total_s"] = time.perf_counter() - started
    (tmp / "zoo.json").write_text(json.dumps(meta, indent=2))
    tv = true_values_payload(meta["gamma"], [e["name"] for e in entries], returns, paired_seeds)
    (tmp / "true_values.json").write_text(json.dumps(tv, indent=2))


def true_values_payload(
    gamma: float, names: list[str], returns, paired_seeds: list[int]
) -> dict[str, Any]:
    """A zoo's `true_values.json`: each candidate's mean, stderr and every paired return."""
    mean, se = summarise(returns)
    return {
        "gamma": gamma,
        "paired_seeds": paired_seeds,
        "policies": [
            {
                "name": name,
                "mean": m,
                "stderr": s,
                "n_episodes": int(returns.shape[1]),
                "returns": row.tolist(),
            }
            for name, m, s, row in zip(names, mean, se, returns, strict=True)
        ],
    }


def load_offline_zoo(
    dir: str | os.PathLike | None = None, *, variant: OfflineZooVariant = "deterministic"
) -> Zoo:
    """Load an offline zoo saved by :func:`build_offline_zoo`.

    `variant` names the zoo expected at `dir` (and its default cache directory).

    Only each checkpoint's ``policy`` component is read
    (``Checkpoint(policy=...).load(path, components=["policy"])``).

    Raises:
        FileNotFoundError: no zoo at ``dir`` (build it with :func:`build_offline_zoo`).
        ValueError: the zoo at ``dir`` is another zoo or another format.
    """
    _config(variant, False)
    name = _NAMES[variant]
    path = Path(dir) if dir is not None else default_zoo_dir(name)
    return load_checkpoint_zoo(path, name, _FORMAT_VERSION, "build_offline_zoo()")


def load_checkpoint_zoo(path: Path, name: str, format_version: int, builder: str) -> Zoo:
    """A zoo whose candidates are ``torchrl.checkpoint`` directories and whose true values
    hold each candidate's paired per-episode returns (the offline and the suite zoos)."""
    from torchrl.checkpoint import Checkpoint

    meta = read_zoo_meta(path, name, format_version, builder)
    policies = []
    for entry in meta["policies"]:
        p = make_policy(entry["config"])
        Checkpoint(policy=p).load(path / entry["checkpoint"], components=["policy"])
        policies.append(p.eval())
    tv = {e["name"]: e for e in json.loads((path / "true_values.json").read_text())["policies"]}
    returns = [tv[e["name"]]["returns"] for e in meta["policies"]]
    return assemble_zoo(
        name, path, meta, policies, episode_returns=torch.tensor(returns, dtype=torch.float64)
    )


def get_offline_zoo(
    dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    variant: OfflineZooVariant = "deterministic",
    rebuild: bool = False,
    source: Zoo | None = None,
    log: Callable[[str], None] | None = None,
) -> Zoo:
    """Load the offline zoo from ``dir`` (default cache), building it first if it is missing.

    A cached zoo built with another seed or other build settings, or with other versions of
    the simulator, dm-control, gymnasium or torch, is rebuilt, the reason said through `log`
    (else warned). `variant` as in :func:`build_offline_zoo`.
    """
    cfg = _config(variant, fast)
    path = Path(dir) if dir is not None else default_zoo_dir(_NAMES[variant])
    if not rebuild and (path / "zoo.json").is_file():
        zoo = load_offline_zoo(path, variant=variant)
        same = zoo.info.get("seed") == seed and _same_build(zoo.info.get("build_config"), cfg)
        if same and cache_is_current(path, zoo.info, what=_NAMES[variant], log=log):
            return zoo
    return build_offline_zoo(path, seed=seed, fast=fast, variant=variant, source=source, log=log)
