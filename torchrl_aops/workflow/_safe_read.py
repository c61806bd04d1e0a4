"""Reading files someone else wrote: tensors and JSON only, never unpickled, never written.

TorchRL keeps policy weights (`torchrl.checkpoint`, `components/*/state/`) and
replay buffers (`rb.dumps(dir)`, `storage/`) as TensorDict memmap directories:
a `meta.json` per node giving each leaf's dtype and shape, and one raw
`<leaf>.memmap` file per tensor. Loading them with TensorDict runs pickles
(a non-tensor leaf's `other.pickle`, the buffer's `prefetch.pkl`) and opens
the memmaps writable, so a truncated file comes back zero-padded and grown on
disk. This module reads the same layout itself:

- every tensor file is opened read-only and copied into memory, after its
  size was checked against the `meta.json` (a short or long file is an error
  naming it);
- JSON is read with `json`; a leaf that would need unpickling is refused
  with :class:`PickleRefusedError` naming its file, unless the caller trusts
  the files (then the caller uses TorchRL's own loaders instead);
- with `root=`, a file whose real path (symlinks resolved) lies outside `root`
  is refused with :class:`OutsideRootError`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..errors import DataError, UnsafeFileError
from ..errors import TruncatedFileError as _TruncatedFileError

_META = "meta.json"


class PickleRefusedError(UnsafeFileError):
    """A file would have to be unpickled to be read, and pickles are not trusted."""

    def __init__(self, path: Path, what: str = "a pickled object") -> None:
        super().__init__(
            f"{path} holds {what}; reading it would run code from the file. Pass "
            "`trust_pickles=True` (CLI: --trust-pickles) only if you trust where it came from."
        )
        self.path = path


class TruncatedFileError(_TruncatedFileError):
    """A tensor file's size does not match the dtype and shape its metadata gives."""

    def __init__(self, path: Path, expected: int, got: int) -> None:
        super().__init__(
            f"{path} is {got} bytes where its meta.json says {expected} (truncated or "
            "overwritten); it was not read."
        )
        self.path = path


class OutsideRootError(UnsafeFileError):
    """A path (through a symlink) leads outside the directory being read."""

    def __init__(self, path: Path, root: Path) -> None:
        super().__init__(
            f"{path} is a symlink to {path.resolve()}, outside {root}; pass "
            "`follow_symlinks=True` (CLI: --follow-symlinks) to read it anyway."
        )
        self.path = path


def check_inside(path: Path, root: Path | None) -> None:
    """Raise :class:`OutsideRootError` if `path`'s real location is not under `root`."""
    if root is None:
        return
    real = path.resolve()
    if not real.is_relative_to(root.resolve()):
        raise OutsideRootError(path, root)


def read_json(path: Path, *, root: Path | None = None) -> Any:
    """`json.load` of `path`, with errors naming the file."""
    check_inside(path, root)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(f"{path} is not valid JSON ({err}).") from err


def _dtype(name: Any, path: Path) -> torch.dtype:
    dtype = getattr(torch, str(name).removeprefix("torch."), None)
    if not isinstance(dtype, torch.dtype):
        raise DataError(f"{path}: unknown dtype {name!r} in meta.json.")
    return dtype


def read_tensor_file(
    path: Path, dtype: torch.dtype, shape: list[int], *, root: Path | None = None
) -> torch.Tensor:
    """Copy a raw tensor file into memory, opened read-only, after checking its size.

    Raises:
        TruncatedFileError: the file is not `prod(shape) * itemsize` bytes.
    """
    check_inside(path, root)
    numel = math.prod(int(s) for s in shape)
    expected = numel * dtype.itemsize
    got = path.stat().st_size
    if got != expected:
        raise TruncatedFileError(path, expected, got)
    out = torch.empty(numel, dtype=dtype)
    if expected:
        # numpy's stubs make an ndarray a Buffer only from Python 3.12 on.
        view = memoryview(out.view(torch.uint8).numpy())  # type: ignore[arg-type]
        with open(path, "rb") as f:  # read-only: the input is never written
            n = f.readinto(view)
        if n != expected:
            raise TruncatedFileError(path, expected, n)
    return out.reshape([int(s) for s in shape])


def read_memmap_dir(
    directory: Path, *, root: Path | None = None, allow_non_tensors: bool = True
) -> dict[str, Any]:
    """The tensors of a TensorDict memmap directory, as a nested dict.

    Args:
        directory: a directory written by `TensorDict.memmap` / `tensordict.save`.

    Keyword Args:
        root: refuse files whose real path is outside `root` (symlinks).
        allow_non_tensors: keep JSON non-tensor leaves (skipped otherwise);
            pickled ones are always refused.

    Returns:
        `{"__batch_size__": [...], key: tensor | nested dict | json value}`.

    Raises:
        PickleRefusedError: a leaf is stored as a pickle.
        TruncatedFileError: a tensor file's size does not match its metadata.
        ValueError: missing or malformed metadata (the file is named).
    """
    meta_path = directory / _META
    if not meta_path.is_file():
        raise DataError(f"Expected TensorDict metadata at {meta_path}; there is none.")
    meta = read_json(meta_path, root=root)
    if not isinstance(meta, Mapping):
        raise DataError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}.")
    out: dict[str, Any] = {"__batch_size__": list(meta.get("shape", []))}
    for key, entry in meta.items():
        if (
            key.startswith("_")
            or key in ("shape", "device", "names")
            or not isinstance(entry, Mapping)
        ):
            continue
        if "dtype" in entry and "shape" in entry:
            if entry.get("is_nested"):
                raise DataError(f"{meta_path}: leaf {key!r} is a nested tensor (unsupported).")
            out[key] = read_tensor_file(
                directory / f"{key}.memmap",
                _dtype(entry["dtype"], meta_path),
                list(entry["shape"]),
                root=root,
            )
            continue
        sub = directory / key
        kind = str(entry.get("type", ""))
        if "NonTensor" in kind:
            value = _read_non_tensor(sub, root=root)
            if allow_non_tensors:
                out[key] = value
            continue
        if not (sub / _META).is_file():
            raise DataError(f"{meta_path}: entry {key!r} ({kind or entry}) has no {sub / _META}.")
        out[key] = read_memmap_dir(sub, root=root, allow_non_tensors=allow_non_tensors)
    return out


def _read_non_tensor(directory: Path, *, root: Path | None) -> Any:
    meta_path = directory / _META
    meta = read_json(meta_path, root=root) if meta_path.is_file() else {}
    if isinstance(meta, Mapping) and "data" in meta:
        return meta["data"]
    pickles = (
        sorted(p for p in directory.iterdir() if p.name != _META) if directory.is_dir() else []
    )
    raise PickleRefusedError(pickles[0] if pickles else directory, "a pickled non-tensor leaf")


def check_sizes(directory: Path) -> None:
    """Check every tensor file of a memmap tree against its metadata (nothing is read)."""
    for meta_path in sorted(directory.rglob(_META)):
        meta = read_json(meta_path)
        if not isinstance(meta, Mapping):
            continue
        for key, entry in meta.items():
            if isinstance(entry, Mapping) and "dtype" in entry and "shape" in entry:
                path = meta_path.parent / f"{key}.memmap"
                expected = (
                    math.prod(int(s) for s in entry["shape"])
                    * _dtype(entry["dtype"], meta_path).itemsize
                )
                got = path.stat().st_size if path.exists() else 0
                if got != expected:
                    raise TruncatedFileError(path, expected, got)


def decode_state_schema(value: Any, tensors: Mapping[str, torch.Tensor], where: Path) -> Any:
    """Rebuild a state dict from a `torchrl.checkpoint` `state.json` schema (JSON only)."""
    from collections import OrderedDict

    if not isinstance(value, Mapping) or "kind" not in value:
        raise DataError(f"{where}: malformed state schema entry {str(value)[:80]!r}.")
    kind = value["kind"]
    if kind == "tensor":
        key = value.get("key")
        if key is None or key not in tensors:  # (None is never a key: they are str)
            raise DataError(f"{where}: the schema names tensor {key!r}, absent from state/.")
        return tensors[key]
    if kind in ("dict", "ordered_dict"):
        mapping: dict = OrderedDict() if kind == "ordered_dict" else {}
        for k, item in value.get("items", []):
            mapping[decode_state_schema(k, tensors, where)] = decode_state_schema(
                item, tensors, where
            )
        if value.get("metadata") is not None:
            mapping._metadata = decode_state_schema(  # type: ignore[attr-defined]
                value["metadata"], tensors, where
            )
        return mapping
    if kind in ("list", "tuple"):
        items = [decode_state_schema(v, tensors, where) for v in value.get("items", [])]
        return items if kind == "list" else tuple(items)
    if kind == "torch_size":
        return torch.Size(value["items"])
    if kind == "torch_dtype":
        return _dtype(value["value"], where)
    if kind == "torch_device":
        return torch.device(value["value"])
    if kind == "value":
        return value["value"]
    raise DataError(f"{where}: state schema kind {kind!r} is not read by torchrl_aops.")
