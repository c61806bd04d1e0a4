"""The inputs of a run, checked and read once, before any state is written.

:func:`read_inputs` resolves the dataset and the env, probes the env once, reads and tags
the data once (its content id keys the resume rule, its cache tag the offline caches),
scans the checkpoints once and runs every policy on a few of the data's states; the
result is a :class:`RunInputs`, and nobody reads the inputs again. A bad input fails
here, naming its argument.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ...errors import ArgumentError
from ...offline.support import FEW_TRANSITIONS, check_transitions, count_transitions
from ..checkpoints import CandidateSet, CheckpointSkippedWarning
from ..datasets import DatasetSource, conform_actions, dataset_id, load_dataset, resolve_dataset
from ..factories import UserFunctionError, resolve_env
from ..loggers import SelectionLogger, check_logger_kind, make_logger


@dataclass
class RunInputs:
    """A run's inputs as :func:`read_inputs` left them: checked, read, tagged.

    Attributes:
        env_factory: builds the env (resolved from its name once).
        data: the offline data, its actions in the env's encoding.
        data_id: the data's content id (it must match on resume).
        cache_tag: what keys the offline caches (a scheme's own key, else `data_id`).
        transitions: how many transitions the data holds.
        candidates: the scanned checkpoints.
        policies: the loaded policies that passed the check, by candidate id.
        skipped: `"path: reason"` of each checkpoint that could not be used.
        warnings: what the user should know of the inputs (for the report).
    """

    env_factory: Callable[[], Any]
    data: Any
    data_id: str
    cache_tag: str
    transitions: int
    candidates: CandidateSet
    policies: dict[str, torch.nn.Module]
    skipped: tuple[str, ...]
    warnings: list[str] = field(default_factory=list)


def read_inputs(
    checkpoint_dir: Path,
    *,
    policy_factory: Callable[[], torch.nn.Module] | str,
    dataset: Any,
    env: Any,
    dataset_options: Mapping[str, Any] | None = None,
    trust_pickles: bool = False,
    follow_symlinks: bool = False,
    say: Callable[[str], None] = lambda _msg: None,
) -> RunInputs:
    """The env probed, the data read, the checkpoints scanned and their policies checked."""
    probe_env = None
    notes: list[str] = []
    try:
        source = resolve_dataset(dataset, options=dataset_options)
        env_factory = resolve_env(env)
        probe_env = build_env(env_factory, env)
        say("reading the dataset")
        if isinstance(source, DatasetSource):
            data = source.load()  # bad data fails here, before any state is written
        else:
            data = load_dataset(source, trust_pickles=trust_pickles)
        data_id = dataset_id(data)
        data = conform_actions(data, action_spec=probe_env.action_spec)  # integer or one-hot
        transitions = _check_data_size(data, notes, say)
        cache_tag = source.cache_key if isinstance(source, DatasetSource) else data_id
        say("scanning the checkpoints")
        cands, skipped = load_candidates(
            checkpoint_dir,
            policy_factory,
            trust_pickles=trust_pickles,
            follow_symlinks=follow_symlinks,
        )
        loaded = {c.id: cands.load(c.id) for c in cands.present}
        for cid, reason in check_policies(loaded, data, probe_env, env).items():
            skipped = (*skipped, f"{cands[cid].path}: {reason}")
            del loaded[cid]
        if not loaded:
            raise ArgumentError(
                f"Found no usable checkpoint in {str(checkpoint_dir)!r}; every one was "
                f"skipped (first: {skipped[0]})."
            )
    finally:
        if probe_env is not None and not getattr(probe_env, "is_closed", True):
            probe_env.close()
    return RunInputs(
        env_factory, data, data_id, cache_tag, transitions, cands, loaded, skipped, notes
    )


def _check_data_size(data: Any, notes: list[str], say: Callable[[str], None]) -> int:
    """Too few transitions for the estimates: refused; few: a note for the report."""
    n = check_transitions(count_transitions(data), "the off-policy estimates (`dataset`)")
    if n < FEW_TRANSITIONS:
        notes.append(
            f"the offline data holds {n} transitions (fewer than {FEW_TRANSITIONS}): the "
            "off-policy estimates and their error bars rest on little data"
        )
        say(f"warning: {notes[-1]}")
    return n


def load_candidates(
    checkpoint_dir: str | os.PathLike,
    policy_factory: Callable[[], torch.nn.Module] | str,
    *,
    trust_pickles: bool = False,
    follow_symlinks: bool = False,
) -> tuple[CandidateSet, tuple[str, ...]]:
    """Scan `checkpoint_dir`; returns the set and `"path: reason"` of each skipped checkpoint.

    `trust_pickles` and `follow_symlinks` are those of
    :class:`~torchrl_aops.workflow.checkpoints.CandidateSet`.

    Raises:
        ValueError: the directory does not exist or holds no usable checkpoint.
    """
    directory = Path(checkpoint_dir).expanduser().absolute()
    if not directory.is_dir():
        raise ArgumentError(
            f"Expected `checkpoint_dir` {str(directory)!r} to be a directory; it is not."
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CheckpointSkippedWarning)
        cands = CandidateSet(
            directory,
            policy_factory,
            trust_pickles=trust_pickles,
            follow_symlinks=follow_symlinks,
        )
    skipped = tuple(str(s) for s in cands.skipped)
    if not cands.present:
        raise ArgumentError(
            f"Found no usable checkpoint in {str(directory)!r}"
            + (f" ({len(skipped)} skipped: {skipped[0]})" if skipped else "")
            + "; check the directory and `policy_factory`."
        )
    return cands, skipped


def build_env(env_factory: Callable[[], Any], env: Any) -> Any:
    from torchrl.envs import EnvBase

    name = env if isinstance(env, str) else getattr(env, "__name__", repr(env))
    try:
        built = env_factory()
    except UserFunctionError:
        raise  # names --env and the function already
    except Exception as err:
        raise ArgumentError(
            f"Could not build the env {name!r} given as `env`: {type(err).__name__}: "
            f"{' '.join(str(err).split())[:300]}"
        ) from err
    if not isinstance(built, EnvBase):
        raise ArgumentError(
            f"Expected `env` {name!r} to build a TorchRL env (EnvBase), got {type(built).__name__}."
        )
    return built


def check_policies(
    policies: Mapping[str, torch.nn.Module], data: Any, env: Any, env_name: Any
) -> dict[str, str]:
    """Run each policy on a few dataset states; `{id: reason}` of those that fail.

    A policy that raises or acts nan/inf on the data is skipped; one that
    does not fit the env (or the env the data) is an error.
    """
    from tensordict import TensorDictBase
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = data if isinstance(data, TensorDictBase) else data[:]
    sample = td[: min(16, td.shape[0])]
    action_key = "action"
    bad: dict[str, str] = {}
    name = env_name if isinstance(env_name, str) else repr(env_name)
    obs_keys = list(env.observation_spec.keys(True, True))
    read = {  # what the policies read, where they say (TensorDictModule.in_keys)
        k for p in policies.values() for k in getattr(p, "in_keys", None) or ()
    }
    if read:
        obs_keys = [k for k in obs_keys if k in read]
    missing = [k for k in obs_keys if k not in sample.keys(True, True)]
    if missing:
        raise ArgumentError(
            f"Expected the dataset to hold the observations of env {name!r} ({obs_keys}), "
            f"got no {missing}; check `dataset` and `env`."
        )
    for key in obs_keys:
        want, got = env.observation_spec[key].shape, sample.get(key).shape[1:]
        if got != want:
            raise ArgumentError(
                f"Expected the dataset's observation {key!r} to have the shape {tuple(want)} of "
                f"env {name!r}, got {tuple(got)}; check `dataset` and `env`."
            )
    shape = env.action_spec.shape
    if action_key in sample.keys() and sample.get(action_key).shape[1:] != shape:
        raise ArgumentError(
            f"Expected the dataset's actions to have the shape {tuple(shape)} of env {name!r}'s "
            f"action spec, got {tuple(sample.get(action_key).shape[1:])}."
        )
    first_ok = None
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for cid, policy in policies.items():
            try:
                out = policy(sample.clone())
                act = out.get(action_key)
            except Exception as err:
                bad[cid] = f"the policy fails on the dataset's states ({type(err).__name__}: {err})"
                continue
            if act.is_floating_point() and not torch.isfinite(act).all():
                bad[cid] = "the policy's actions on the dataset's states are nan/inf"
                continue
            if first_ok is None:
                first_ok = policy
    if first_ok is not None:
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                act = first_ok(env.reset()).get(action_key)
        except Exception as err:
            raise ArgumentError(
                f"Expected the policies to act in env {name!r}; the first one fails on its "
                f"reset state: {type(err).__name__}: {' '.join(str(err).split())[:300]}"
            ) from err
        if tuple(act.shape[-len(shape) :] if len(shape) else ()) != tuple(shape):
            raise ArgumentError(
                f"Expected the policies' actions to have the shape {tuple(shape)} of env "
                f"{name!r}'s action spec, got {tuple(act.shape)}."
            )
    return bad


def logger_spec(logger: Any, logger_dir: Any, exp_name: Any) -> tuple[Any, Any, Any] | None:
    """`(logger, logger_dir, exp_name)` checked before any work; `None` without a logger."""
    if logger is None:
        if logger_dir is not None or exp_name is not None:
            raise ArgumentError(
                "Expected `logger` (a kind such as 'tensorboard') with `logger_dir` or "
                "`exp_name`; pass it, or leave them out."
            )
        return None
    if not isinstance(logger, str):
        if logger_dir is not None or exp_name is not None:
            raise ArgumentError(
                "Expected `logger_dir` and `exp_name` only with a logger kind: a logger "
                "object has its own directory and name."
            )
        SelectionLogger(logger)  # a TypeError now for anything that cannot log scalars
        return logger, None, None
    check_logger_kind(logger)
    if exp_name is not None and (not isinstance(exp_name, str) or not exp_name.strip()):
        raise ArgumentError(f"Expected `exp_name` to be a non-empty string, got {exp_name!r}.")
    directory = None if logger_dir is None else Path(logger_dir).expanduser().absolute()
    if directory is not None and directory.exists() and not directory.is_dir():
        raise ArgumentError(
            f"Expected `logger_dir` {str(directory)!r} to be a directory; it is a file."
        )
    return logger, directory, exp_name


def open_logger(spec: tuple[Any, Any, Any] | None, default_dir: Path) -> SelectionLogger | None:
    """The run's logger from its :func:`logger_spec` (a kind is made in `default_dir` unless
    the spec names a directory); `None` without one."""
    if spec is None:
        return None
    logger, logger_dir, exp_name = spec
    if isinstance(logger, str):
        directory = default_dir if logger_dir is None else logger_dir
        return SelectionLogger(make_logger(logger, directory, exp_name or "select"), owns=True)
    return SelectionLogger(logger)
