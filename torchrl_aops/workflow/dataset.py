"""The offline dataset of a selection: read safely, identified by its content.

:func:`load_dataset` reads a replay buffer directory written by `rb.dumps(dir)`
as tensors and JSON only (no unpickling, memmaps opened read-only, sizes
checked against the metadata; see `docs/security.md`), and
:func:`dataset_id` names data by a hash of its content, so a resumed run can
tell the same data under another path from other data under the same path.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch

__all__ = ["dataset_id", "load_dataset"]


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

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10))
        >>> _ = rb.extend(TensorDict({"observation": torch.arange(6.0).reshape(3, 2)}, [3]))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     rb.dumps(d)
        ...     td = load_dataset(d)
        >>> td["observation"].tolist()
        [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]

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

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> a = TensorDict({"observation": torch.zeros(4, 2)}, [4])
        >>> dataset_id(a) == dataset_id(a.clone()), dataset_id(a) == dataset_id(a + 1)
        (True, False)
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
