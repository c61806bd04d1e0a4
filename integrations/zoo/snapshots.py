"""Policy zoos with ground truth: real trained policies, an offline dataset, true values.

Two zoos, built with TorchRL and the real simulators:

- ``"cartpole_swingup"``: dm-control cartpole swingup (continuous, 1000-step
  episodes) through :class:`torchrl.envs.DMControlEnv` + ``CatTensors`` +
  ``DoubleToFloat``. Candidates are snapshots of short TD3 runs
  (:class:`torchrl.objectives.TD3Loss`) from two seeds.
- ``"cartpole_v1"``: gymnasium ``CartPole-v1`` (discrete, 500-step episodes)
  through :class:`torchrl.envs.GymEnv`. Candidates are snapshots of short DQN
  runs (:class:`torchrl.objectives.DQNLoss`, double DQN) from two seeds.

The offline dataset of each zoo comes from a behaviour policy that is none of
the candidates: every episode draws one snapshot (the untrained one included)
and perturbs it (Gaussian action noise or uniform actions for swingup,
epsilon-greedy for CartPole). For swingup the mixture favours later snapshots
(``stage_bias``) at three noise levels over 100 episodes (collected on the raw
simulator), so that the fast swing-ups and upright states of the good
candidates are covered; see ``TrainConfig.behaviour_noise``. The true value
of each candidate is its mean discounted return (``gamma=0.99``) from the
initial state over online episodes run in the raw simulator, with its
standard error.

A zoo directory holds::

    zoo.json             # name, build settings and timings, one config per policy
    true_values.json     # per policy: mean, stderr, n_episodes (and gamma)
    dataset/             # ReplayBuffer.dumps(): the offline transitions
    policies/<name>.pt   # each policy's state dict; make_policy(config) rebuilds it

Requires the ``envs`` extra (``dm-control``, ``mujoco``, ``gymnasium``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_aops.errors import ArgumentError, MissingFileError

from ._policies import make_policy
from ._snapshot_build import (
    _BUILD_CONFIGS,
    _policy_config,
    _snapshot_candidates,
    _snapshot_dataset,
    _train_snapshot_runs,
)
from ._snapshot_build import _behaviours as _behaviours  # the tests reach it here
from ._training import summarise, true_values_dmc, true_values_gym
from .prebuilt import install_prebuilt
from .versions import cache_is_current, installed_versions

ZooName = Literal[
    "cartpole_swingup", "cartpole_v1", "cartpole_swingup_offline", "cartpole_swingup_offline_noisy"
]
# The zoos of online-training snapshots built here.
ZOO_NAMES: tuple[str, ...] = ("cartpole_swingup", "cartpole_v1")
_OFFLINE = "cartpole_swingup_offline"
_NOISY = "cartpole_swingup_offline_noisy"
# With the offline-trained zoos of :mod:`torchrl_aops.integrations.zoo.offline` (built and
# loaded there, by get_offline_zoo; make_zoo_env and default_zoo_dir take every name).
ALL_ZOO_NAMES: tuple[str, ...] = (*ZOO_NAMES, _OFFLINE, _NOISY)
CACHE_ENV_VAR = "TORCHRL_AOPS_CACHE"
GAMMA = 0.99
_FORMAT_VERSION = 1

__all__ = [
    "ALL_ZOO_NAMES",
    "CACHE_ENV_VAR",
    "ZOO_NAMES",
    "Zoo",
    "build_zoo",
    "default_zoo_dir",
    "get_zoo",
    "load_zoo",
    "make_zoo_env",
    "make_named_env",
    "make_policy",
    "write_zoo_dir",
    "zoo_cache_dir",
]

_OBS_DIM = {"cartpole_swingup": 5, "cartpole_v1": 4, _OFFLINE: 5, _NOISY: 5}
_TASK_STEPS = {"cartpole_swingup": 1000, "cartpole_v1": 500, _OFFLINE: 1000, _NOISY: 1000}


def _check_name(name: str) -> str:
    if name not in ALL_ZOO_NAMES:
        raise ArgumentError(f"Expected `name` in {ALL_ZOO_NAMES}, got {name!r}.")
    return name


def _check_snapshot_zoo(name: str) -> None:
    if name in (_OFFLINE, _NOISY):
        raise ArgumentError(
            f"Expected `name` in {ZOO_NAMES}, got {name!r}: the offline-trained zoo is built and "
            "loaded by torchrl_aops.integrations.zoo.get_offline_zoo()."
        )


def default_zoo_dir(name: str) -> Path:
    """Cache directory of a zoo: ``$TORCHRL_AOPS_CACHE/zoo/<name>``.

    Without the variable: ``~/.cache/torchrl_aops/zoo/<name>``.
    """
    return zoo_cache_dir() / _check_name(name)


def zoo_cache_dir() -> Path:
    """The folder of every cached zoo: ``$TORCHRL_AOPS_CACHE/zoo`` (without the variable:
    ``~/.cache/torchrl_aops/zoo``)."""
    root = os.environ.get(CACHE_ENV_VAR)
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "torchrl_aops"
    return base / "zoo"


def make_zoo_env(name: str, *, seed: int = 0, max_steps: int | None = None):
    """The TorchRL environment of a zoo, with ``observation``, ``step_count`` and ``is_init`` keys.

    Args:
        name: one of :data:`ALL_ZOO_NAMES`.
        seed: environment seed.
        max_steps: cap on the episode length (a ``StepCounter`` truncation);
            ``None`` keeps the task's own limit (1000 steps for swingup, 500
            for CartPole-v1).

    Returns:
        A `torchrl.envs.TransformedEnv`.
    """
    from torchrl.envs import (
        CatTensors,
        Compose,
        DMControlEnv,
        DoubleToFloat,
        GymEnv,
        InitTracker,
        StepCounter,
        TransformedEnv,
    )

    _check_name(name)
    if name in ("cartpole_swingup", _OFFLINE, _NOISY):
        base = DMControlEnv("cartpole", "swingup")
        transform = Compose(
            CatTensors(["position", "velocity"], "observation"),
            DoubleToFloat(),
            StepCounter(max_steps),
            InitTracker(),
        )
    else:
        base = GymEnv("CartPole-v1", categorical_action_encoding=True)
        transform = Compose(StepCounter(max_steps), InitTracker())
    env = TransformedEnv(base, transform)
    env.set_seed(seed)
    return env


def make_named_env(env: str, *, seed: int = 0, max_steps: int | None = None):
    """:func:`torchrl_aops.integrations.envs.build_env` (gymnasium's discrete actions as
    integer indices) with the zoo envs' ``StepCounter(max_steps)`` and ``InitTracker``.

    Examples:
        >>> env = make_named_env("gymnasium:CartPole-v1", max_steps=5)
        >>> env.rollout(10)["next", "truncated"].nonzero()[0].tolist()  # capped at 5 steps
        [4, 0]
    """
    from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

    from ..envs import build_env, parse_env_name

    lib, _ = parse_env_name(env)
    kw = {"categorical_action_encoding": True} if lib == "gymnasium" else {}
    out = build_env(env, **kw)
    if isinstance(out, TransformedEnv):  # dm-control's concatenated observation
        out.append_transform(Compose(StepCounter(max_steps), InitTracker()))
    else:
        out = TransformedEnv(out, Compose(StepCounter(max_steps), InitTracker()))
    out.set_seed(seed)
    return out


@dataclass
class Zoo:
    """A loaded policy zoo.

    Attributes:
        name: the zoo's name.
        dataset: the offline transitions, a :class:`torchrl.data.ReplayBuffer`.
        policies: the `K` candidate policy modules (read ``"observation"``,
            write ``"action"``).
        policy_names: `K` names (``"seed<r>_frames<n>"``).
        true_values: `(K,)` float64 mean discounted return (``gamma``).
        true_stderr: `(K,)` float64 standard error of ``true_values``.
        n_episodes: `(K,)` int64 online episodes behind each true value.
        gamma: the discount.
        path: the directory the zoo was loaded from.
        info: the rest of ``zoo.json`` (build settings, timings, versions).
        episode_returns: `(K, E)` float64 discounted return of every true-value
            episode, where the zoo stores them (the offline zoo: episode `e`
            of every policy starts from the same seeded state), else None.
    """

    name: str
    dataset: Any
    policies: list[TensorDictModuleBase]
    policy_names: list[str]
    true_values: torch.Tensor
    true_stderr: torch.Tensor
    n_episodes: torch.Tensor
    gamma: float
    path: Path
    info: dict[str, Any] = field(default_factory=dict)
    episode_returns: torch.Tensor | None = None

    def make_env(self, *, seed: int = 0):
        """The zoo's TorchRL environment (episode cap as in the build)."""
        cap = self.info.get("train_config", {}).get("max_steps")
        if "env" in self.info:  # a suite zoo: the env by its name (integrations.envs)
            return make_named_env(self.info["env"], seed=seed, max_steps=cap)
        return make_zoo_env(
            self.name, seed=seed, max_steps=None if cap == _TASK_STEPS[self.name] else cap
        )


def build_zoo(
    name: str,
    out_dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    log: Callable[[str], None] | None = None,
    progress: bool = False,
) -> Zoo:
    """Train the candidates, collect the dataset, measure true values and save the zoo.

    Args:
        name: one of :data:`ALL_ZOO_NAMES`.
        out_dir: where to write the zoo; default :func:`default_zoo_dir`. An
            existing zoo there is replaced; the write is atomic (a temporary
            sibling directory renamed at the end).
        seed: seeds the training runs (``seed``, ``seed + 1``, …), the dataset
            and the evaluation episodes.
        fast: a tiny build (seconds, few candidates, 50-step episodes) for tests.
        log: optional callback receiving one line per stage.
        progress: a progress bar of the training frames on stderr (rich).

    Returns:
        The built :class:`Zoo`, loaded back from ``out_dir``.
    """
    _check_name(name)
    _check_snapshot_zoo(name)
    cfg = _BUILD_CONFIGS[(name, bool(fast))]
    out = Path(out_dir) if out_dir is not None else default_zoo_dir(name)
    say = log or (lambda msg: None)
    cap = None if cfg.max_steps == _TASK_STEPS[name] else cfg.max_steps
    env_fn = lambda: make_zoo_env(name, seed=seed, max_steps=cap)  # noqa: E731
    pconfig = _policy_config(name, cfg.hidden)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    runs = _train_snapshot_runs(name, cfg, env_fn, pconfig, seed, say, progress)
    timings["train_s"] = time.perf_counter() - t0
    names, states, policies = _snapshot_candidates(runs, pconfig)

    t = time.perf_counter()
    dataset = _snapshot_dataset(name, runs, cfg, env_fn, seed)
    timings["dataset_s"] = time.perf_counter() - t
    say(f"{name}: dataset of {len(dataset)} transitions in {timings['dataset_s']:.1f}s")

    t = time.perf_counter()
    evaluate = true_values_dmc if name == "cartpole_swingup" else true_values_gym
    returns = evaluate(
        policies,
        episodes=cfg.eval_episodes,
        max_steps=cfg.max_steps,
        gamma=GAMMA,
        seed=seed + 10_000,
    )
    mean, se = summarise(returns)
    timings["true_values_s"] = time.perf_counter() - t
    say(
        f"{name}: true values of {len(policies)} policies in {timings['true_values_s']:.1f}s "
        f"(range {min(mean):.2f}..{max(mean):.2f}, max stderr {max(se):.3f})"
    )

    def fill(tmp: Path) -> None:
        dataset.dumps(tmp / "dataset")
        (tmp / "policies").mkdir()
        entries = []
        for pname, state in zip(names, states, strict=True):
            torch.save(state, tmp / "policies" / f"{pname}.pt")
            entries.append({"name": pname, "file": f"policies/{pname}.pt", "config": pconfig})
        timings["total_s"] = time.perf_counter() - t0
        meta = {
            "format_version": _FORMAT_VERSION,
            "name": name,
            "gamma": GAMMA,
            "seed": seed,
            "fast": bool(fast),
            "train_config": asdict(cfg),
            "dataset": {"dir": "dataset", "size": len(dataset)},
            "policies": entries,
            "timings": timings,
            "versions": installed_versions(),
        }
        (tmp / "zoo.json").write_text(json.dumps(meta, indent=2))
        tv = {
            "gamma": GAMMA,
            "policies": [
                {"name": n, "mean": m, "stderr": s, "n_episodes": int(returns.shape[1])}
                for n, m, s in zip(names, mean, se, strict=True)
            ],
        }
        (tmp / "true_values.json").write_text(json.dumps(tv, indent=2))

    write_zoo_dir(out, fill)
    say(f"{name}: saved to {out} ({timings['total_s']:.1f}s in all)")
    return load_zoo(name, out)


def write_zoo_dir(out: Path, fill: Callable[[Path], None]) -> None:
    """Write a zoo directory atomically: `fill(tmp)` writes a temporary sibling of `out`, which
    then replaces `out` (an existing zoo there included); on any error nothing changes."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        fill(tmp)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_zoo(name: str, dir: str | os.PathLike | None = None) -> Zoo:
    """Load a zoo saved by :func:`build_zoo`.

    Args:
        name: one of :data:`ALL_ZOO_NAMES`; must match the saved zoo.
        dir: the zoo directory; default :func:`default_zoo_dir`.

    Raises:
        FileNotFoundError: no zoo at ``dir`` (build it with :func:`build_zoo`).
        ValueError: the zoo at ``dir`` is another zoo or another format.
    """

    _check_name(name)
    _check_snapshot_zoo(name)
    path = Path(dir) if dir is not None else default_zoo_dir(name)
    meta = read_zoo_meta(path, name, _FORMAT_VERSION, f"build_zoo({name!r}, ...)")
    policies = []
    for entry in meta["policies"]:
        p = make_policy(entry["config"])
        p.load_state_dict(torch.load(path / entry["file"], weights_only=True))
        policies.append(p.eval())
    return assemble_zoo(name, path, meta, policies)


def get_zoo(
    name: str,
    dir: str | os.PathLike | None = None,
    *,
    seed: int = 0,
    fast: bool = False,
    rebuild: bool = False,
    log: Callable[[str], None] | None = None,
    progress: bool = False,
) -> Zoo:
    """Load the zoo from ``dir`` (default cache), building it first if it is missing.

    A missing zoo that a checkout ships prebuilt (``data/zoo/<name>``, the main job's;
    :mod:`~torchrl_aops.integrations.zoo.prebuilt`) is copied there instead, every file's
    hash checked, and then checked as any cached zoo.

    A cached zoo built with another seed or other build settings (``fast``, or
    a newer version of this module's budgets), or with other versions of the simulator,
    dm-control, gymnasium or torch, is rebuilt, the reason said through `log` (else warned);
    see docs/reproducibility.md for a zoo saved before the versions were recorded.
    """
    _check_snapshot_zoo(_check_name(name))
    path = Path(dir) if dir is not None else default_zoo_dir(name)
    if not rebuild and not fast and seed == 0 and not (path / "zoo.json").is_file():
        install_prebuilt(name, path, log=log)  # a checkout ships the main job's zoo built
    if not rebuild and (path / "zoo.json").is_file():
        zoo = load_zoo(name, path)
        cfg = json.loads(json.dumps(asdict(_BUILD_CONFIGS[(name, bool(fast))])))
        same = zoo.info.get("seed") == seed and zoo.info.get("train_config") == cfg
        if same and cache_is_current(path, zoo.info, what=name, log=log):
            return zoo
    return build_zoo(name, path, seed=seed, fast=fast, log=log, progress=progress)


def read_zoo_meta(path: Path, name: str, format_version: int, builder: str) -> dict[str, Any]:
    """The `zoo.json` of the zoo at `path`, checked to be zoo `name` in `format_version`.

    Raises:
        FileNotFoundError: no `zoo.json` (the message says to call `builder`).
        ValueError: another zoo or another format.
    """
    meta_file = path / "zoo.json"
    if not meta_file.is_file():
        raise MissingFileError(
            f"No zoo at {str(path)!r} (missing zoo.json); build it with {builder}."
        )
    meta = json.loads(meta_file.read_text())
    if meta.get("name") != name or meta.get("format_version") != format_version:
        raise ArgumentError(
            f"Expected zoo {name!r} (format {format_version}) at {str(path)!r}, got "
            f"{meta.get('name')!r} (format {meta.get('format_version')}); "
            f"rebuild it with {builder.split('(')[0]}."
        )
    return meta


def assemble_zoo(name: str, path: Path, meta: dict[str, Any], policies: list, **extra: Any) -> Zoo:
    """A :class:`Zoo` from a zoo directory's `zoo.json` (`meta`), its loaded policies and the
    dataset and true values stored beside them (read as tensors and JSON only: the dump's
    `prefetch.pkl` is not unpickled; see docs/security.md)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from torchrl_aops.workflow.datasets import load_dataset

    rb = ReplayBuffer(storage=LazyTensorStorage(meta["dataset"]["size"]))
    rb.extend(load_dataset(path / meta["dataset"]["dir"]))
    tv = {e["name"]: e for e in json.loads((path / "true_values.json").read_text())["policies"]}
    names = [e["name"] for e in meta["policies"]]
    return Zoo(
        name=name,
        dataset=rb,
        policies=policies,
        policy_names=names,
        true_values=torch.tensor([tv[n]["mean"] for n in names], dtype=torch.float64),
        true_stderr=torch.tensor([tv[n]["stderr"] for n in names], dtype=torch.float64),
        n_episodes=torch.tensor([tv[n]["n_episodes"] for n in names], dtype=torch.int64),
        gamma=float(meta["gamma"]),
        path=path,
        info=meta,
        **extra,
    )
