"""Offline datasets named by a string, as a command line gives them: the one dispatch.

`dataset` (of :func:`torchrl_aops.workflow.pipeline.select_checkpoints` and the
`--dataset` option of the CLI) may be:

- a replay buffer or a TensorDict of transitions (used as is);
- a directory written by `rb.dumps(dir)`;
- `"<scheme>:<location>"` for a scheme registered under the entry-point
  group `torchrl_aops.datasets` (this package registers `mcap` from
  `torchrl_aops.integrations.mcap`: `"mcap:logs/*.mcap"` with the option
  `spec`); a third-party package adds its own format the same way::

      [project.entry-points."torchrl_aops.datasets"]
      lerobot = "my_pkg.data:dataset_scheme"  # dataset_scheme(location, **options) -> DatasetSource

- `"module:function"` (or `"file.py:function"`): a zero-argument loader
  returning a replay buffer or a TensorDict of transitions (Minari, D4RL, your own).

Each resolves to a :class:`DatasetSource`: a cache key (so FQE values and
fingerprints computed on the data are reused while the data and the reading
settings are unchanged) and a loader called at most once, when the data is needed.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from .dataset import dataset_id

__all__ = [
    "DATASET_ENTRY_POINT_GROUP",
    "DatasetSource",
    "dataset_schemes",
    "resolve_dataset",
]

DATASET_ENTRY_POINT_GROUP = "torchrl_aops.datasets"


@dataclass
class DatasetSource:
    """Offline data known by a cache key, loaded at most once.

    Attributes:
        name: what the user gave (`"mcap:logs/*.mcap"`, `"my_pkg.data:load"`).
        cache_key: a string that changes whenever the loaded data would.
        loader: zero-argument callable returning a replay buffer or a TensorDict.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> src = DatasetSource("ones", "k1", lambda: TensorDict({"x": torch.ones(3)}, [3]))
        >>> src.load().shape, src.load() is src.load()
        (torch.Size([3]), True)
    """

    name: str
    cache_key: str
    loader: Callable[[], Any] = field(repr=False)
    _data: Any = field(default=None, repr=False, compare=False)

    def load(self) -> Any:
        """The data (loaded on the first call)."""
        if self._data is None:
            self._data = _check_data(self.loader(), self.name)
        return self._data


def dataset_schemes() -> dict[str, Any]:
    """The registered dataset schemes (`{"mcap": <entry point>, ...}`), lower-cased."""
    return {ep.name.lower(): ep for ep in entry_points(group=DATASET_ENTRY_POINT_GROUP)}


def _check_data(data: Any, name: str) -> Any:
    from tensordict import TensorDictBase
    from torchrl.data import ReplayBuffer

    if isinstance(data, (ReplayBuffer, TensorDictBase)):
        return data
    raise TypeError(
        f"Expected the dataset {name!r} to give a torchrl ReplayBuffer or a TensorDict of "
        f"transitions, got {type(data).__name__}."
    )


def _function_source(spec: str) -> DatasetSource:
    from .factories import resolve_factory

    loader = resolve_factory(spec.replace("`factory`", "`dataset`"))
    data = _check_data(loader(), spec)
    return DatasetSource(spec, dataset_id(data), lambda: data, data)


def resolve_dataset(dataset: Any, *, options: Mapping[str, Any] | None = None) -> Any:
    """Resolve `dataset` to a replay buffer, a TensorDict, an `rb.dumps` directory or a source.

    Args:
        dataset: a replay buffer or TensorDict (returned as is), a
            :class:`DatasetSource`, a path of an `rb.dumps` directory (returned as a
            `Path`; read by `load_dataset`), `"<scheme>:<location>"` of a registered
            scheme (see :func:`dataset_schemes`) or `"module:function"`.

    Keyword Args:
        options: keyword arguments of the scheme (for `mcap`: `spec`, `strict`, `reward_fn`).

    Returns:
        What `compute_fqe` and `compute_fingerprints` take.

    Raises:
        ValueError: an unknown scheme, a missing path, a loader that cannot be
            imported, or options given to a dataset that takes none.
        TypeError: a loader returning something else than transitions.

    Examples:
        >>> resolve_dataset("no/such/dir")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: Expected `dataset` ... got 'no/such/dir' ...
    """
    opts = {k: v for k, v in dict(options or {}).items() if v is not None}
    if isinstance(dataset, DatasetSource):
        return dataset
    if not isinstance(dataset, (str, os.PathLike)):
        if opts:
            raise ValueError(
                f"Expected no dataset options for an in-memory dataset, got {sorted(opts)}."
            )
        return _check_data(dataset, type(dataset).__name__)
    text = os.fspath(dataset)
    path = Path(text).expanduser()
    schemes = dataset_schemes()
    scheme, sep, rest = text.partition(":")
    if isinstance(dataset, Path) or path.exists() or not sep:
        if not path.exists():
            names = ", ".join(f"'{s}:...'" for s in sorted(schemes)) or "none registered"
            raise ValueError(
                f"Expected `dataset` to be an existing `rb.dumps` directory, '<scheme>:<location>' "
                f"(schemes: {names}) or 'module:function', got {text!r}: no such file or directory."
            )
        if opts:
            raise ValueError(
                f"Expected no dataset options (got {sorted(opts)}) for the replay buffer directory "
                f"{text!r}; options such as --mcap-spec go with 'mcap:PATH'."
            )
        return path
    if scheme.strip().lower() in schemes:
        source = schemes[scheme.strip().lower()].load()(rest, **opts)
        if not isinstance(source, DatasetSource):
            raise TypeError(
                f"Expected the dataset scheme {scheme!r} to return a DatasetSource, got "
                f"{type(source).__name__}."
            )
        return source
    if opts:
        raise ValueError(
            f"Expected no dataset options (got {sorted(opts)}) for the loader {text!r}."
        )
    try:
        return _function_source(text)
    except (ValueError, TypeError) as err:
        names = ", ".join(f"'{s}:...'" for s in sorted(schemes)) or "none registered"
        raise type(err)(
            f"Expected `dataset` to be an `rb.dumps` directory, '<scheme>:<location>' (schemes: "
            f"{names}) or a 'module:function' loader, got {text!r}: {err}"
        ) from err
