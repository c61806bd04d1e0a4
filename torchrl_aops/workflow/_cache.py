"""Cached offline steps of a selection run: FQE values and action fingerprints.

Both are keyed by candidate id (and by the dataset and settings), so a rerun
or a resumed run evaluates only candidates it has not seen.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from .files import atomic_torch_save, atomic_write_bytes

FQE_FILE = "fqe.json"
FINGERPRINT_FILE = "fingerprints.pt"


def load_dataset(dataset: Any, *, trust_pickles: bool = False) -> Any:
    """The offline data: a `ReplayBuffer` or TensorDict as is, or a directory from `rb.dumps(dir)`.

    A directory is read as tensors and JSON only: `storage/meta.json` gives
    each leaf's dtype and shape, every `*.memmap` is opened read-only and its
    size checked, and `prefetch.pkl` (a pickle `rb.dumps` writes beside the
    storage) is never opened. `trust_pickles=True` loads it with
    `ReplayBuffer.loads` instead, which unpickles it.

    Returns:
        A TensorDict of the stored transitions, `(N,)` (or the buffer given,
        or a `ReplayBuffer` when `trust_pickles=True`).

    Raises:
        ValueError: the directory is not a dumped replay buffer, holds no
            transitions, or a file is truncated or pickled (the file is named).
    """
    if not isinstance(dataset, (str, os.PathLike)):
        return dataset
    from tensordict import TensorDict

    from ._safe_read import check_sizes, read_json, read_memmap_dir

    path = Path(dataset).expanduser()
    meta = path / "storage" / "meta.json"
    if not (path / "buffer_metadata.json").is_file() or not meta.is_file():
        raise ValueError(
            f"Expected `dataset` {str(path)!r} to be a replay buffer directory written by "
            "`rb.dumps(dir)` (with buffer_metadata.json and storage/meta.json); it is not."
        )
    storage_meta_path = path / "storage" / "storage_metadata.json"
    storage_meta = read_json(storage_meta_path) if storage_meta_path.is_file() else {}
    if storage_meta.get("is_pytree"):
        raise ValueError(
            f"Expected `dataset` {str(path)!r} to hold a TensorDict storage, got a pytree storage "
            f"({storage_meta_path}); convert it to a TensorDict replay buffer."
        )
    check_sizes(path / "storage")  # a truncated memmap is an error, in both modes
    if trust_pickles:
        from torchrl.data import LazyTensorStorage, ReplayBuffer

        max_size = int(read_json(meta)["shape"][0])
        rb = ReplayBuffer(storage=LazyTensorStorage(max_size))
        rb.loads(path)
        if len(rb) == 0:
            raise ValueError(
                f"Expected transitions in `dataset` {str(path)!r}, got an empty buffer."
            )
        return rb
    tree = read_memmap_dir(path / "storage", allow_non_tensors=False)
    capacity = int((tree["__batch_size__"] or [0])[0])
    length = int(storage_meta.get("len", capacity))
    if length <= 0:
        raise ValueError(f"Expected transitions in `dataset` {str(path)!r}, got an empty buffer.")
    if length > capacity:
        raise ValueError(
            f"{storage_meta_path} says {length} transitions, more than the {capacity} rows of "
            f"{meta}; the dataset is inconsistent."
        )

    def build(node: dict[str, Any]) -> TensorDict:
        items = {k: build(v) if isinstance(v, dict) else v for k, v in node.items()}
        batch = items.pop("__batch_size__")
        return TensorDict(items, batch_size=batch)

    return build(tree)[:length]


def dataset_id(dataset: Any, *, trust_pickles: bool = False) -> str:
    """Content hash of the offline data (not its path): what FQE and fingerprints depend on.

    Args:
        dataset: a TensorDict, a `ReplayBuffer` or a directory (read with :func:`load_dataset`).

    Returns:
        `"sha256:<16 hex>"` over every tensor leaf's key, dtype, shape and bytes.
    """
    from tensordict import TensorDictBase

    data = load_dataset(dataset, trust_pickles=trust_pickles)
    td = data if isinstance(data, TensorDictBase) else data[:]
    digest = hashlib.sha256()
    flat = td.flatten_keys(".")
    for key in sorted(flat.keys(include_nested=True, leaves_only=True)):
        value = flat.get(key)
        if not isinstance(value, torch.Tensor):
            continue
        t = value.detach().to("cpu").contiguous()
        digest.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(bytes(t.reshape(-1).view(torch.uint8).numpy()))
    return "sha256:" + digest.hexdigest()[:16]


def _dataset_tag(dataset: Any) -> str:
    if isinstance(dataset, (str, os.PathLike)):
        return str(Path(dataset).expanduser().absolute())
    return f"{type(dataset).__name__}[{len(dataset)}]"


def _read_cache(path: Path, read: Any) -> Any:
    """A cache file's content, or `None` (with a warning naming it) when it is unreadable."""
    if not path.is_file():
        return None
    try:
        stored = read(path)
        if not isinstance(stored, dict):
            raise ValueError(f"expected a mapping, got {type(stored).__name__}")
        return stored
    except Exception as err:  # any damage: the cache is rebuilt from the inputs
        warnings.warn(
            f"Cache {path} is unreadable ({' '.join(str(err).split())[:200]}); rebuilding it.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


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
    data_id: str | None = None,
    trust_pickles: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """FQE value and standard error of each candidate, cached in `out_dir/fqe.json`.

    Only candidates missing from the cache (for the same dataset, `gamma`,
    `seed` and `fqe_kwargs`) are evaluated. `data_id` identifies the data in
    the cache key (:func:`dataset_id`; the path, or the type and length, when
    `None`). An unreadable cache is rebuilt.

    Returns:
        `(values, stderrs)`, `(K,)` float64 each, in the order of `ids`.
    """
    from ..offline.fqe import FQE

    kwargs = dict(fqe_kwargs or {})
    path = Path(out_dir) / FQE_FILE
    tag = data_id if data_id is not None else _dataset_tag(dataset)
    key = _key({"gamma": gamma, "seed": seed, "fqe": kwargs, "data": tag})
    cache: dict[str, Any] = {}
    stored = _read_cache(path, lambda p: json.loads(p.read_text()))
    if stored is not None and stored.get("key") == key and isinstance(stored.get("values"), dict):
        cache = {
            c: v
            for c, v in stored["values"].items()
            if isinstance(v, dict) and {"value", "stderr"} <= set(v)
        }
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo:
        kwargs.setdefault("progress", progress)
        result = FQE([policies[i] for i in todo], gamma=gamma, seed=seed, **kwargs).fit(
            load_dataset(dataset, trust_pickles=trust_pickles)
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
    data_id: str | None = None,
    trust_pickles: bool = False,
) -> torch.Tensor:
    """`(K, K)` action distances of the candidates; actions cached in `out_dir/fingerprints.pt`."""
    from ..offline.fingerprint import PolicyFingerprint

    path = Path(out_dir) / FINGERPRINT_FILE
    tag = data_id if data_id is not None else _dataset_tag(dataset)
    key = _key({"num_states": num_states, "seed": seed, "data": tag})
    cache: dict[str, torch.Tensor] = {}
    stored = _read_cache(path, lambda p: torch.load(p, weights_only=True))
    if stored is not None and stored.get("key") == key and isinstance(stored.get("actions"), dict):
        cache = {c: a for c, a in stored["actions"].items() if isinstance(a, torch.Tensor)}
    fp = PolicyFingerprint(num_states=num_states, seed=seed)
    todo = [i for i, cid in enumerate(ids) if cid not in cache]
    if todo:
        fp.fit(load_dataset(dataset, trust_pickles=trust_pickles))
        actions = fp([policies[i] for i in todo])
        for j, i in enumerate(todo):
            cache[ids[i]] = actions[j].clone()
        atomic_torch_save({"key": key, "actions": cache}, path)
    return fp.distances(torch.stack([cache[c] for c in ids]))
