"""Entry points: the `mcap:` dataset scheme and the `mcap` recorder of the workflow's CLI."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from torchrl_aops.workflow.datasets import DatasetSource
from torchrl_aops.workflow.factories import resolve_factory

from .reader import dataset_key, read_mcap
from .spec import McapSpec, _as_spec

__all__ = ["dataset_scheme"]


def dataset_scheme(
    location: str,
    *,
    spec: McapSpec | str | os.PathLike | dict | None = None,
    strict: bool = False,
    reward_fn: Callable | str | None = None,
    progress: bool = False,
    storage: str = "auto",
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
        raise ValueError(
            f"Expected an MCAP spec for dataset 'mcap:{location}'; pass --mcap-spec FILE "
            "(a TOML file, see docs/mcap.md) or dataset_options={'spec': ...}."
        )
    spec = _as_spec(spec)
    if isinstance(reward_fn, str):
        reward_fn = resolve_factory(reward_fn)
    sources: Any = [s for s in location.split(",") if s.strip()] if "," in location else location
    key = dataset_key(sources, spec, reward_fn=reward_fn, strict=strict)
    return DatasetSource(
        f"mcap:{location}",
        key,
        lambda: read_mcap(
            sources, spec, reward_fn=reward_fn, strict=strict, progress=progress, storage=storage
        ),
    )
