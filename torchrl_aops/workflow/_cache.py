"""Cached offline steps of a selection run: FQE values and action fingerprints.

Both are keyed by candidate id (and by the dataset and settings), so a rerun
or a resumed run evaluates only candidates it has not seen.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import torch

from ..errors import DataError
from .datasets import DatasetSource, conform_actions, dataset_id, load_dataset
from .files import atomic_torch_save, atomic_write_bytes
from .rundir import RunDir
from .settings import plain_settings


class OPEValues(NamedTuple):
    """One OPE source's estimates of the candidates, in the order of their ids.

    Attributes:
        value: `(K,)` float64 estimates; nan where there is none (diverged).
        stderr: `(K,)` float64 standard errors; nan where there is none.
        diagnostics: name -> `K` plain values (float, bool, int, or `None`: not known,
            e.g. in an entry cached before the diagnostic was kept).
    """

    value: torch.Tensor
    stderr: torch.Tensor
    diagnostics: dict[str, list[Any]]


def _dataset_tag(dataset: Any) -> str:
    key = getattr(dataset, "cache_key", None)  # a workflow.datasets.DatasetSource
    if isinstance(key, str):
        return key
    return dataset_id(dataset)  # the content, as `select` keys it: the commands share caches


def _read_cache(path: Path, read: Any) -> Any:
    """A cache file's content, or `None` (with a warning naming it) when it is unreadable."""
    if not path.is_file():
        return None
    try:
        stored = read(path)
        if not isinstance(stored, dict):
            raise DataError(f"expected a mapping, got {type(stored).__name__}")
        return stored
    except Exception as err:  # any damage: the cache is rebuilt from the inputs
        warnings.warn(
            f"Cache {path} is unreadable ({' '.join(str(err).split())[:200]}); rebuilding it.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def _materialize(dataset: Any, trust_pickles: bool = False, policies: Sequence[Any] = ()) -> Any:
    """The data, its discrete actions in the policies' encoding (integer or one-hot)."""
    if isinstance(dataset, DatasetSource):
        data = dataset.load()
    else:
        data = load_dataset(dataset, trust_pickles=trust_pickles)
    return conform_actions(data, policies=policies)


def _key(payload: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[
        :16
    ]


# ------------------------------------------------------------------ OPE steps


def compute_fqe(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike | RunDir,
    *,
    gamma: float,
    seed: int,
    fqe_kwargs: Mapping[str, Any] | None = None,
    progress: bool = False,
    data_id: str | None = None,
    trust_pickles: bool = False,
    cached_only: bool = False,
) -> OPEValues | None:
    """FQE value, standard error and diagnostics of each candidate, cached in `out_dir/fqe.json`.

    Only candidates missing from the cache (for the same dataset, `gamma`,
    `seed` and `fqe_kwargs`) are evaluated. `data_id` identifies the data in
    the cache key (:func:`dataset_id`; the path, or the type and length, when
    `None`). An unreadable cache is rebuilt. With `cached_only`, nothing is
    evaluated: `None` when any candidate is missing from the cache.

    Returns:
        :class:`OPEValues` in the order of `ids` (nan where FQE diverged), with the
        diagnostics `td_error` (root-mean-square held-out TD error, reward units),
        `diverged`, `steps` (gradient steps run) and `stopped_early` (early stopping
        ended it before `num_steps`).
    """
    from ..offline.fqe import FQE, FQEConfig

    kwargs = dict(fqe_kwargs or {})
    config = FQEConfig(**{"progress": progress, **kwargs, "gamma": gamma, "seed": seed})
    path = RunDir(out_dir).fqe_file
    tag = data_id if data_id is not None else _dataset_tag(dataset)
    # The settings that differ from FQE's defaults, as the keyword arguments were keyed
    # before FQEConfig: the same settings keep the same key (and their cache).
    settings = {
        k: v
        for k, v in config.to_dict(changed_only=True).items()
        if k not in ("gamma", "seed", "progress")
    }
    key = _key({"gamma": gamma, "seed": seed, "fqe": settings, "data": tag})
    cache: dict[str, Any] = {}
    cache.update(_read_values(path, key, {"value", "stderr"}))
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo and cached_only:
        return None
    if todo:
        chosen = [policies[i] for i in todo]
        result = FQE(chosen, config).fit(_materialize(dataset, trust_pickles, chosen))
        for j, i in enumerate(todo):
            diverged, steps = bool(result.diverged[j]), int(result.num_steps[j])
            cache[ids[i]] = {
                "value": _json_float(result.value[j]),
                "stderr": _json_float(result.stderr[j]),
                "td_error": _json_float(result.td_error[j]),
                "diverged": diverged,
                "steps": steps,
                "stopped_early": not diverged and steps < config.num_steps,
                "message": result.messages[j],
            }
        _write_values(path, key, gamma, cache)
    return _columns(cache, ids)


def fingerprint_actions(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike | RunDir,
    *,
    num_states: int,
    seed: int = 0,
    data_id: str | None = None,
    trust_pickles: bool = False,
    fit: bool = False,
) -> tuple[Any, torch.Tensor]:
    """The fingerprint and the candidates' actions on its states, cached in `fingerprints.pt`.

    Returns:
        `(fingerprint, actions)`: a :class:`~torchrl_aops.offline.fingerprint.PolicyFingerprint`
        (fitted when anything was computed, or with `fit=True`) and `(K, S, *action_shape)`.
    """
    from ..offline.fingerprint import PolicyFingerprint

    path = RunDir(out_dir).fingerprint_file
    tag = data_id if data_id is not None else _dataset_tag(dataset)
    key = _key({"num_states": num_states, "seed": seed, "data": tag})
    cache: dict[str, torch.Tensor] = {}
    stored = _read_cache(path, lambda p: torch.load(p, weights_only=True))
    if stored is not None and stored.get("key") == key and isinstance(stored.get("actions"), dict):
        cache = {c: a for c, a in stored["actions"].items() if isinstance(a, torch.Tensor)}
    fp = PolicyFingerprint(num_states=num_states, seed=seed)
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo or fit:
        chosen = [policies[i] for i in todo]
        fp.fit(_materialize(dataset, trust_pickles, chosen or list(policies)))
    if todo:
        actions = fp(chosen)
        for j, i in enumerate(todo):
            cache[ids[i]] = actions[j].clone()
        atomic_torch_save({"key": key, "actions": cache}, path)
    return fp, torch.stack([cache[c] for c in ids])


def compute_fingerprints(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike | RunDir,
    *,
    num_states: int,
    seed: int = 0,
    data_id: str | None = None,
    trust_pickles: bool = False,
) -> torch.Tensor:
    """`(K, K)` action distances of the candidates; actions cached in `out_dir/fingerprints.pt`."""
    fp, actions = fingerprint_actions(
        ids,
        policies,
        dataset,
        out_dir,
        num_states=num_states,
        seed=seed,
        data_id=data_id,
        trust_pickles=trust_pickles,
    )
    return fp.distances(actions)


def support_feature(
    feature: str,
    *,
    ope: torch.Tensor,
    data: Any,
    gamma: float,
    fingerprint: Any = None,
    actions: torch.Tensor | None = None,
) -> torch.Tensor:
    """`(K,)` distance of each candidate from the data, for a `"support"` kind of `ope_trust`.

    `"excess"`: how far its OPE value lies above the data's best episode return (0 for a
    candidate without an estimate); `"action"`: the mean distance of its actions from the
    data's on the fingerprint states.

    Raises:
        ValueError: the data cannot give the feature (no episode starts for `"excess"`).
    """
    from ..offline.support import behaviour_actions, support_distances, value_excess

    if feature == "action":
        assert actions is not None  # the run passes its fingerprint's actions with this feature
        behaviour = behaviour_actions(fingerprint, data)
        return support_distances(actions, behaviour, scale=fingerprint.action_scale)
    finite = torch.isfinite(ope)
    out = torch.zeros(ope.shape[0], dtype=torch.float64)
    try:
        if finite.any():
            out[finite] = value_excess(ope[finite], data, gamma=gamma)
    except KeyError as err:
        raise DataError(
            f"Expected the dataset to mark episode starts for the trust feature 'excess' "
            f"({' '.join(str(err).split())[:200]}); use --trust-feature action "
            '(`trust_feature="action"`).'
        ) from None
    return out


def compute_model_based(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike | RunDir,
    *,
    gamma: float,
    seed: int,
    model_kwargs: Mapping[str, Any] | None = None,
    progress: bool = False,
    data_id: str | None = None,
    trust_pickles: bool = False,
    cached_only: bool = False,
) -> OPEValues | None:
    """Model-based value, standard error and diagnostics of each candidate, cached.

    Cached in the run directory's `model_based.json` like FQE's values: only candidates
    missing from the cache (for the same dataset, `gamma`, `seed` and settings) are
    evaluated, all of them in one ensemble fit (with `cached_only`: none, `None` returned
    when any is missing).

    Returns:
        :class:`OPEValues` in the order of `ids` (nan where a rollout diverged), with
        the diagnostics `disagreement` (the ensemble's
        disagreement along the policy's rollouts, `None` where diverged) and `diverged`.
    """
    from ..offline.model_based import ModelBasedConfig, ModelBasedOPE

    kwargs = dict(model_kwargs or {})
    config = ModelBasedConfig(**{"progress": progress, **kwargs, "gamma": gamma, "seed": seed})
    path = RunDir(out_dir).model_file
    tag = data_id if data_id is not None else _dataset_tag(dataset)
    key = _key({"gamma": gamma, "seed": seed, "model": plain_settings(kwargs), "data": tag})
    cache: dict[str, Any] = {}
    cache.update(_read_values(path, key, {"value", "stderr", "disagreement"}))
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo and cached_only:
        return None
    if todo:
        result = _fit_model(
            ModelBasedOPE([policies[i] for i in todo], config),
            _materialize(dataset, trust_pickles),
            RunDir(out_dir).model_ensemble_file,
            key,
        )
        for j, i in enumerate(todo):
            cache[ids[i]] = {
                "value": _json_float(result.value[j]),
                "stderr": _json_float(result.stderr[j]),
                "disagreement": _json_float(result.disagreement[j]),
                "diverged": bool(result.diverged[j]),
                "message": result.messages[j],
            }
        _write_values(path, key, gamma, cache)
    return _columns(cache, ids)


def _fit_model(estimator: Any, data: Any, path: Path, key: str) -> Any:
    """`estimator.fit(data)` in the ensemble cached at `path` under `key` (candidates added
    to a run later are only rolled out: the training reads no policy), else trained there."""
    from tensordict import TensorDict

    from ..offline.model_based import EnsembleMismatchError

    stored = _read_cache(path, lambda p: torch.load(p, weights_only=True))
    if stored is not None and stored.get("key") == key and isinstance(stored.get("model"), dict):
        try:
            return estimator.fit(data, ensemble=TensorDict(stored["model"]))
        except EnsembleMismatchError as err:  # damaged: trained again, as any unreadable cache
            warnings.warn(
                f"Cache {path} does not fit ({' '.join(str(err).split())[:200]}); rebuilding it.",
                RuntimeWarning,
                stacklevel=3,
            )
    result = estimator.fit(data)
    atomic_torch_save({"key": key, "model": result.model.to_dict()}, path)
    return result


def _json_float(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _columns(cache: Mapping[str, Any], ids: Sequence[str]) -> OPEValues:
    """The cached values and errors of `ids` as tensors (nan for none), the rest as diagnostics."""

    def column(name: str) -> torch.Tensor:
        vals = [cache[c].get(name) for c in ids]
        return torch.tensor(
            [float("nan") if v is None else float(v) for v in vals], dtype=torch.float64
        )

    names = sorted({n for c in ids for n in cache[c]} - {"value", "stderr", "message"})
    diagnostics = {n: [cache[c].get(n) for c in ids] for n in names}
    return OPEValues(column("value"), column("stderr"), diagnostics)


def _read_values(path: Path, key: str, wanted: set[str]) -> dict[str, Any]:
    """The per-candidate entries of a values cache (FQE's, the model's) under `key`, or none."""
    stored = _read_cache(path, lambda p: json.loads(p.read_text()))
    if stored is None or stored.get("key") != key or not isinstance(stored.get("values"), dict):
        return {}
    return {c: v for c, v in stored["values"].items() if isinstance(v, dict) and wanted <= set(v)}


def _write_values(path: Path, key: str, gamma: float, values: Mapping[str, Any]) -> None:
    payload = {"key": key, "gamma": gamma, "values": dict(values)}
    atomic_write_bytes(path, (json.dumps(payload, indent=1) + "\n").encode())
