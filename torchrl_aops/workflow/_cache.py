"""Cached offline steps of a selection run: FQE values and action fingerprints.

Both are keyed by candidate id (and by the dataset and settings), so a rerun
or a resumed run evaluates only candidates it has not seen.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from .files import atomic_torch_save, atomic_write_bytes

FQE_FILE = "fqe.json"
FINGERPRINT_FILE = "fingerprints.pt"


def load_dataset(dataset: Any) -> Any:
    """The offline data: a `ReplayBuffer` or TensorDict as is, or a directory from `rb.dumps(dir)`.

    Raises:
        ValueError: the directory is not a dumped replay buffer.
    """
    if not isinstance(dataset, (str, os.PathLike)):
        return dataset
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    path = Path(dataset).expanduser()
    meta = path / "storage" / "meta.json"
    if not (path / "buffer_metadata.json").is_file() or not meta.is_file():
        raise ValueError(
            f"Expected `dataset` {str(path)!r} to be a replay buffer directory written by "
            "`rb.dumps(dir)` (with buffer_metadata.json and storage/meta.json); it is not."
        )
    max_size = int(json.loads(meta.read_text())["shape"][0])
    rb = ReplayBuffer(storage=LazyTensorStorage(max_size))
    rb.loads(path)
    if len(rb) == 0:
        raise ValueError(f"Expected transitions in `dataset` {str(path)!r}, got an empty buffer.")
    return rb


def _dataset_tag(dataset: Any) -> str:
    key = getattr(dataset, "cache_key", None)  # a workflow.datasets.DatasetSource
    if isinstance(key, str):
        return key
    if isinstance(dataset, (str, os.PathLike)):
        return str(Path(dataset).expanduser().absolute())
    return f"{type(dataset).__name__}[{len(dataset)}]"


def _materialize(dataset: Any) -> Any:
    from .datasets import DatasetSource

    return dataset.load() if isinstance(dataset, DatasetSource) else load_dataset(dataset)


def _key(payload: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[
        :16
    ]


# ------------------------------------------------------------------ OPE steps


def compute_fqe(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike,
    *,
    gamma: float = 0.99,
    seed: int = 0,
    fqe_kwargs: Mapping[str, Any] | None = None,
    progress: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """FQE value and standard error of each candidate, cached in `out_dir/fqe.json`.

    Only candidates missing from the cache (for the same dataset, `gamma`,
    `seed` and `fqe_kwargs`) are evaluated.

    Returns:
        `(values, stderrs)`, `(K,)` float64 each, in the order of `ids`.
    """
    from ..offline.fqe import FQE

    kwargs = dict(fqe_kwargs or {})
    path = Path(out_dir) / FQE_FILE
    key = _key({"gamma": gamma, "seed": seed, "fqe": kwargs, "data": _dataset_tag(dataset)})
    cache: dict[str, Any] = {}
    if path.is_file():
        stored = json.loads(path.read_text())
        if stored.get("key") == key:
            cache = stored["values"]
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo:
        kwargs.setdefault("progress", progress)
        result = FQE([policies[i] for i in todo], gamma=gamma, seed=seed, **kwargs).fit(
            _materialize(dataset)
        )
        for j, i in enumerate(todo):
            cache[ids[i]] = {
                "value": float(result.value[j]),
                "stderr": float(result.stderr[j]),
                "message": result.messages[j],
            }
        payload = {"key": key, "gamma": gamma, "values": cache}
        atomic_write_bytes(path, (json.dumps(payload, indent=1) + "\n").encode())
    values = torch.tensor([cache[c]["value"] for c in ids], dtype=torch.float64)
    stderrs = torch.tensor([cache[c]["stderr"] for c in ids], dtype=torch.float64)
    return values, stderrs


def compute_fingerprints(
    ids: Sequence[str],
    policies: Sequence[Any],
    dataset: Any,
    out_dir: str | os.PathLike,
    *,
    num_states: int = 1000,
    seed: int = 0,
) -> torch.Tensor:
    """`(K, K)` action distances of the candidates; actions cached in `out_dir/fingerprints.pt`."""
    from ..offline.fingerprint import PolicyFingerprint

    path = Path(out_dir) / FINGERPRINT_FILE
    key = _key({"num_states": num_states, "seed": seed, "data": _dataset_tag(dataset)})
    cache: dict[str, torch.Tensor] = {}
    if path.is_file():
        stored = torch.load(path, weights_only=True)
        if stored.get("key") == key:
            cache = dict(stored["actions"])
    fp = PolicyFingerprint(num_states=num_states, seed=seed)
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo:
        fp.fit(_materialize(dataset))
        actions = fp([policies[i] for i in todo])
        for j, i in enumerate(todo):
            cache[ids[i]] = actions[j].clone()
        atomic_torch_save({"key": key, "actions": cache}, path)
    return fp.distances(torch.stack([cache[c] for c in ids]))
