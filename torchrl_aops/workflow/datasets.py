"""The offline dataset of a selection: named by a string, read safely, identified by content.

`dataset` (of :func:`torchrl_aops.workflow.run.front.select_checkpoints` and the
`--dataset` option of the CLI) may be:

- a replay buffer or a TensorDict of transitions (used as is);
- a directory written by `rb.dumps(dir)`, read by :func:`load_dataset` as
  tensors and JSON only (no unpickling, memmaps opened read-only, sizes
  checked against the metadata; see `docs/security.md`);
- `"<scheme>:<location>"` for a scheme registered under the entry-point
  group `torchrl_aops.datasets` (this package registers `mcap` from
  `torchrl_aops.integrations.mcap`: `"mcap:logs/*.mcap"` with the option
  `spec`); a third-party package adds its own format the same way::

      [project.entry-points."torchrl_aops.datasets"]
      lerobot = "my_pkg.data:dataset_scheme"  # dataset_scheme(location, **options) -> DatasetSource

- `"<prefix>:<id>"` for a prefix of TorchRL's dataset registry
  (`torchrl.data.datasets.load_dataset`: `minari:`, `d4rl:`, `openx:`, ...,
  :func:`torchrl_dataset_prefixes`), read from local data only (`download=False`;
  a Minari dataset from the local Minari store, `MINARI_DATASETS_PATH`) unless the
  options say `download=True` (`--dataset-download`); other options go to the
  dataset's constructor (`--dataset-option root=DIR`);
- `"module:function"` (or `"file.py:function"`): a zero-argument loader
  returning a replay buffer or a TensorDict of transitions (your own format).

Discrete actions are taken as they come (integers `(N,)`, `(N, 1)` or one-hot)
and converted once, where the data is read, to the encoding of the env and the
policies (:func:`conform_actions`).

:func:`resolve_dataset` is the one dispatch: the string forms resolve to a
:class:`DatasetSource`, a cache key (so FQE values and fingerprints computed
on the data are reused while the data and the reading settings are
unchanged) and a loader called at most once, when the data is needed.
:func:`dataset_id` names data by a hash of its content, so a resumed run can
tell the same data under another path from other data under the same path.
(Until 0.2 the reader and the hash lived in `torchrl_aops.workflow.dataset`,
an alias of this module for one release.)
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import torch

from ..errors import ArgumentTypeError, DataError
from ._actions import conform_actions

__all__ = [
    "DATASET_ENTRY_POINT_GROUP",
    "DatasetSource",
    "conform_actions",
    "dataset_id",
    "dataset_schemes",
    "load_dataset",
    "resolve_dataset",
    "torchrl_dataset_prefixes",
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
    raise ArgumentTypeError(
        f"Expected the dataset {name!r} to give a torchrl ReplayBuffer or a TensorDict of "
        f"transitions, got {type(data).__name__}."
    )


def _function_source(spec: str) -> DatasetSource:
    from .factories import user_function

    loader = user_function(spec, option="--dataset")  # its errors are the user's, not ours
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
        torchrl_aops.errors.DataError: Expected `dataset` ... got 'no/such/dir' ...
    """
    opts = {k: v for k, v in dict(options or {}).items() if v is not None}
    if isinstance(dataset, DatasetSource):
        return dataset
    if not isinstance(dataset, (str, os.PathLike)):
        if opts:
            raise DataError(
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
            raise DataError(
                f"Expected `dataset` to be an existing `rb.dumps` directory, '<scheme>:<location>' "
                f"(schemes: {names}) or 'module:function', got {text!r}: no such file or directory."
            )
        if opts:
            raise DataError(
                f"Expected no dataset options (got {sorted(opts)}) for the replay buffer directory "
                f"{text!r}; options such as --mcap-spec go with 'mcap:PATH'."
            )
        return path
    if scheme.strip().lower() in schemes:
        source = schemes[scheme.strip().lower()].load()(rest, **opts)
        if not isinstance(source, DatasetSource):
            raise ArgumentTypeError(
                f"Expected the dataset scheme {scheme!r} to return a DatasetSource, got "
                f"{type(source).__name__}."
            )
        return source
    if scheme.strip().lower() in torchrl_dataset_prefixes():  # minari:, d4rl:, openx:, ...
        return _torchrl_source(scheme.strip().lower(), rest, opts)
    if opts:
        raise DataError(
            f"Expected no dataset options (got {sorted(opts)}) for the loader {text!r}."
        )
    try:
        return _function_source(text)
    except (ValueError, TypeError) as err:
        names = ", ".join(f"'{s}:...'" for s in sorted({*schemes, *torchrl_dataset_prefixes()}))
        raise type(err)(
            f"Expected `dataset` to be an `rb.dumps` directory, '<scheme>:<location>' (schemes: "
            f"{names}) or a 'module:function' loader, got {text!r}: {err}"
        ) from err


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
        raise DataError(
            f"Expected `dataset` {str(path)!r} to be a replay buffer directory written by "
            "`rb.dumps(dir)` (with buffer_metadata.json and storage/meta.json); it is not."
        )
    storage_meta_path = path / "storage" / "storage_metadata.json"
    storage_meta = read_json(storage_meta_path) if storage_meta_path.is_file() else {}
    if storage_meta.get("is_pytree"):
        raise DataError(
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
            raise DataError(
                f"Expected transitions in `dataset` {str(path)!r}, got an empty buffer."
            )
        return rb
    tree = read_memmap_dir(path / "storage", allow_non_tensors=False)
    capacity = int((tree["__batch_size__"] or [0])[0])
    length = int(storage_meta.get("len", capacity))
    if length <= 0:
        raise DataError(f"Expected transitions in `dataset` {str(path)!r}, got an empty buffer.")
    if length > capacity:
        raise DataError(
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


# --------------------------------------------- TorchRL's registry of datasets

# TorchRL 0.15's built-in prefixes (`torchrl.data.datasets.load_dataset`), used when its
# registry cannot be listed; a package may register more with `register_dataset`.
_TORCHRL_BUILTIN = (
    "atari",
    "atari_dqn",
    "d4rl",
    "gen_dgrl",
    "lerobot",
    "minari",
    "openml",
    "openx",
    "roboset",
    "vd4rl",
)


def torchrl_dataset_prefixes() -> tuple[str, ...]:
    """The prefixes of `torchrl.data.datasets.load_dataset` (`"minari"`, `"d4rl"`, ...).

    `--dataset PREFIX:ID` reads them (after this package's own schemes, see
    :func:`dataset_schemes`), from local data only unless the user allows a download.

    Examples:
        >>> {"minari", "d4rl", "openx"} <= set(torchrl_dataset_prefixes())
        True
    """
    from torchrl.data.datasets import utils

    registry = getattr(utils, "_DATASET_REGISTRY", None)  # not public in TorchRL 0.15
    return tuple(sorted(registry)) if isinstance(registry, dict) else _TORCHRL_BUILTIN


def _torchrl_factory(prefix: str) -> Any:
    from torchrl.data.datasets import utils

    get = getattr(utils, "_get_dataset_factory", None)
    return get(prefix) if get is not None else None


def _minari_local(dataset_id_: str) -> bool:
    """Whether the local Minari store (`MINARI_DATASETS_PATH`) holds the dataset `dataset_id_`."""
    store = Path(os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")).expanduser()
    return (store / dataset_id_ / "data" / "main_data.hdf5").is_file()


def _torchrl_kwargs(prefix: str, name: str, options: dict[str, Any]) -> dict[str, Any]:
    import inspect

    kwargs = dict(options)
    download = bool(kwargs.pop("download", False))
    factory = _torchrl_factory(prefix)
    try:
        target = factory.__init__ if inspect.isclass(factory) else factory  # a buffer class
        params = inspect.signature(target).parameters if factory is not None else {}
    except (TypeError, ValueError):
        params = {}
    if "batch_size" in params:
        kwargs.setdefault("batch_size", 1)  # the whole storage is read, not sampled
    if "download" in params:
        kwargs["download"] = download
    elif params and not download:
        raise DataError(
            f"Expected a dataset that can be read from local data, got '{prefix}:{name}': "
            f"TorchRL's {prefix!r} datasets always download; pass --dataset-download "
            "(dataset_options={'download': True}) to let TorchRL fetch it."
        )
    root = Path(kwargs.get("root") or Path("~/.cache/torchrl", prefix)).expanduser()
    copy = root / name
    pickles = sorted(copy.rglob("*.pickle")) + sorted(copy.rglob("*.pkl")) if copy.is_dir() else []
    if pickles:
        raise DataError(
            f"Refusing to read {str(pickles[0])!r} of dataset '{prefix}:{name}': TorchRL would "
            "unpickle it (it can run code). Delete TorchRL's copy to convert it again, or load "
            "the dataset yourself in a 'module:function' loader if you trust the file."
        )
    return kwargs


def _with_episode_starts(td: Any) -> Any:
    """`is_init` (the first transition of each episode) where the data has none, as FQE needs."""
    keys = td.keys(include_nested=True)
    if "is_init" in keys or "step_count" in keys:
        return td
    n = td.shape[0]
    start = torch.zeros(n, dtype=torch.bool)
    if n:
        start[0] = True
    if "episode" in keys:  # Minari, D4RL with episode ids
        episode = td.get("episode").reshape(n, -1)[:, 0]
        start[1:] = episode[1:] != episode[:-1]
    elif ("next", "done") in keys:
        start[1:] = td.get(("next", "done")).reshape(n, -1).any(-1)[:-1]
    else:
        return td
    return td.set("is_init", start.unsqueeze(-1))


def _minari_transitions(name: str) -> Any:
    """The local Minari store's dataset `name` as TorchRL transitions, through Minari's own API.

    The layout is that of TorchRL's `MinariExperienceReplay` (`observation`, `action`,
    `("next", ...)`, `episode`) plus `is_init`. TorchRL 0.15.0's converter writes its copy
    with `memmap_like`, which keeps shapes and drops the content: every value read back
    is 0 (`tests/workflow/test_torchrl_datasets.py` checks that it still does).
    """
    import minari
    import numpy as np
    from tensordict import TensorDict

    dataset = minari.load_dataset(name)  # local only: Minari downloads on request alone
    parts = []
    for episode in dataset.iterate_episodes():
        obs = episode.observations
        if not isinstance(obs, np.ndarray):
            raise DataError(
                f"Expected the Minari dataset {name!r} to have array observations, got "
                f"{type(obs).__name__}; load it with a 'module:function' loader."
            )
        steps = len(episode.actions)
        terminated = torch.as_tensor(np.asarray(episode.terminations, dtype=bool)).reshape(-1, 1)
        truncated = torch.as_tensor(np.asarray(episode.truncations, dtype=bool)).reshape(-1, 1)
        parts.append(
            TensorDict(
                {
                    "observation": torch.as_tensor(obs[:-1]),
                    "action": torch.as_tensor(np.asarray(episode.actions)),
                    "episode": torch.full((steps,), int(episode.id)),
                    "is_init": torch.arange(steps).reshape(steps, 1) == 0,
                    "next": {
                        "observation": torch.as_tensor(obs[1:]),
                        "reward": torch.as_tensor(np.asarray(episode.rewards)).reshape(steps, 1),
                        "terminated": terminated,
                        "truncated": truncated,
                        "done": terminated | truncated,
                    },
                },
                [steps],
            )
        )
    if not parts:
        raise DataError(f"Expected episodes in the Minari dataset {name!r}, got none.")
    # torch.cat takes TensorDicts (`__torch_function__`); its stubs name tensors only.
    return torch.cat(parts)  # type: ignore[arg-type]


def _torchrl_source(prefix: str, name: str, options: dict[str, Any]) -> DatasetSource:
    from tensordict import TensorDictBase
    from torchrl.data.datasets import load_dataset as torchrl_load_dataset

    spec = f"{prefix}:{name}"
    if prefix == "minari" and not options.get("download") and _minari_local(name):
        unknown = sorted(set(options) - {"download"})
        if unknown:
            raise DataError(
                f"Expected no dataset options for {spec!r} (read from the local Minari store, "
                f"MINARI_DATASETS_PATH), got {unknown}; drop --dataset-option."
            )
        td = _minari_transitions(name)
        return DatasetSource(spec, dataset_id(td), lambda: td, td)
    kwargs = _torchrl_kwargs(prefix, name, options)
    try:
        data = torchrl_load_dataset(spec, **kwargs)
    except (ImportError, OSError, ValueError, KeyError, RuntimeError) as err:
        hint = "" if kwargs.get("download") else " (local data only; --dataset-download fetches it)"
        raise DataError(
            f"Could not read the TorchRL dataset {spec!r}{hint}: {type(err).__name__}: "
            f"{' '.join(str(err).split())[:400]}"
        ) from err
    td = data if isinstance(data, TensorDictBase) else data[:]
    td = _with_episode_starts(td.to_tensordict() if hasattr(td, "to_tensordict") else td)
    return DatasetSource(spec, dataset_id(td), lambda: td, td)
