"""Entry points: the `mcap:` dataset scheme and recorder; `mcap:` in TorchRL's dataset registry."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, cast

from torchrl_aops.errors import DataError
from torchrl_aops.workflow.datasets import DatasetSource
from torchrl_aops.workflow.factories import resolve_factory

from .reader import Storage, dataset_key, read_mcap
from .spec import McapSpec, _as_spec

__all__ = ["dataset_scheme", "register", "torchrl_dataset"]


def dataset_scheme(
    location: str,
    *,
    spec: McapSpec | str | os.PathLike | dict | None = None,
    strict: bool = False,
    reward_fn: Callable | str | None = None,
    progress: bool = False,
    storage: Storage = "auto",
) -> DatasetSource:
    """`"mcap:<path, glob or directory>"` as a dataset (registered under `torchrl_aops.datasets`).

    Args:
        location: what follows `mcap:`; several may be separated by commas.

    Keyword Args:
        spec: the :class:`McapSpec`, its dict or a TOML file (`--mcap-spec`).
        strict: refuse truncated files (`--strict`).
        reward_fn: a callable or `"module:function"` (used when the spec has no reward).
        progress: show a progress bar while reading.
        storage: `"auto"`, `"memory"` or `"memmap"` (see :func:`read_mcap`).

    Returns:
        A `DatasetSource` keyed by the files' contents and the spec; the files
        are decoded only when the data is needed (not on a cache hit).

    Raises:
        ValueError: no spec, or no file matches `location`.
    """
    if spec is None:
        raise DataError(
            f"Expected an MCAP spec for dataset 'mcap:{location}'; pass --mcap-spec FILE "
            "(a TOML file, see docs/mcap.md) or dataset_options={'spec': ...}."
        )
    spec = _as_spec(spec)
    if isinstance(reward_fn, str):
        # A "module:function" reward: resolve_factory checks that it is callable, not its
        # signature (typed as a policy factory's); read_mcap calls it as a reward.
        reward_fn = cast("Callable[..., Any]", resolve_factory(reward_fn))
    sources: Any = [s for s in location.split(",") if s.strip()] if "," in location else location
    key = dataset_key(sources, spec, reward_fn=reward_fn, strict=strict)
    return DatasetSource(
        f"mcap:{location}",
        key,
        lambda: read_mcap(
            sources, spec, reward_fn=reward_fn, strict=strict, progress=progress, storage=storage
        ),
    )


def torchrl_dataset(
    location: str,
    *,
    spec: McapSpec | str | os.PathLike | dict | None = None,
    batch_size: int | None = None,
    strict: bool = False,
    reward_fn: Callable | str | None = None,
    progress: bool = False,
    sampler: Any = None,
    transform: Any = None,
) -> Any:
    """`torchrl.data.datasets.load_dataset("mcap:<location>", spec=...)` (after :func:`register`).

    The transitions of `--dataset mcap:<location> --mcap-spec SPEC`, in a TorchRL
    `TensorDictReplayBuffer` to sample from.

    Args:
        location: what follows `mcap:`: files, globs or directories, comma-separated.

    Keyword Args:
        spec: the :class:`McapSpec`, its dict or a TOML file.
        batch_size: the buffer's sample size.
        strict: refuse truncated files.
        reward_fn: a callable or `"module:function"` (used when the spec has no reward).
        progress: show a progress bar while reading.
        sampler: the buffer's sampler (TorchRL's default when `None`).
        transform: the buffer's transform.

    Returns:
        A `torchrl.data.TensorDictReplayBuffer` holding every transition.
    """
    from tensordict import TensorDictBase
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    source = dataset_scheme(
        location, spec=spec, strict=strict, reward_fn=reward_fn, progress=progress
    )
    data = source.load()
    td = data if isinstance(data, TensorDictBase) else data[:]
    options = {"sampler": sampler} if sampler is not None else {}
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(td.shape[0]),
        batch_size=batch_size,
        transform=transform,
        **options,
    )
    rb.extend(td)
    return rb


def register(*, replace: bool = False) -> None:
    """Register the `mcap:` prefix with TorchRL's `torchrl.data.datasets.register_dataset`.

    Then `torchrl.data.datasets.load_dataset("mcap:logs/*.mcap", spec="spec.toml")`
    works in a user's TorchRL code (see :func:`torchrl_dataset`). Nothing
    registers it on import: TorchRL 0.15 reads no entry points, so a program
    calls this once. Calling it again is a no-op.

    Keyword Args:
        replace: replace another factory already registered under `mcap`.

    Raises:
        ValueError: another factory holds the `mcap` prefix and `replace` is false.

    Examples:
        >>> from torchrl_aops.integrations.mcap import register
        >>> register()
        >>> register()  # again: nothing changes
    """
    from torchrl.data.datasets import register_dataset, utils

    current = getattr(utils, "_DATASET_REGISTRY", {}).get("mcap")
    if current is torchrl_dataset:
        return
    try:
        register_dataset("mcap", torchrl_dataset, replace=replace)
    except KeyError as err:
        raise DataError(
            f"Expected the TorchRL dataset prefix 'mcap' to be free, got {current!r} registered; "
            "pass replace=True to register torchrl_aops' MCAP reader in its place."
        ) from err
