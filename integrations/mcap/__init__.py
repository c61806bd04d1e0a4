"""MCAP adapters: logged episodes in as TorchRL transitions, selection runs out as MCAP.

Needs the `mcap` extra (`pip install torchrl_aops[mcap]`); protobuf and ROS 2
messages need `mcap-protobuf` / `mcap-ros2`. See docs/mcap.md.

- :class:`McapSpec` (and :meth:`McapSpec.from_toml`): which topics and fields
  make observations, actions, rewards and episodes.
- :func:`read_mcap` / :func:`read_transitions`: files, globs or directories to
  a replay buffer / TensorDict of transitions; :func:`dataset_key` their cache key.
- :class:`McapRecorder`: what a selection run did, as MCAP for Foxglove.
- :func:`register`: `mcap:` in TorchRL's dataset registry, so
  `torchrl.data.datasets.load_dataset("mcap:logs/*.mcap", spec=...)` works (called
  explicitly, never on import).
- :class:`McapError` and its subclasses: bad input, naming file, topic and log_time.
"""

from __future__ import annotations

from .errors import (
    EmptyEpisodeError as EmptyEpisodeError,
)
from .errors import (
    FieldMismatchError as FieldMismatchError,
)
from .errors import (
    McapError as McapError,
)
from .errors import (
    NotMcapError as NotMcapError,
)
from .errors import (
    StaleObservationError as StaleObservationError,
)
from .errors import (
    TopicMissingError as TopicMissingError,
)
from .errors import (
    TruncatedMcapError as TruncatedMcapError,
)
from .reader import TruncatedMcapWarning as TruncatedMcapWarning
from .reader import dataset_key as dataset_key
from .reader import expand_paths as expand_paths
from .reader import read_mcap as read_mcap
from .reader import read_transitions as read_transitions
from .recorder import McapRecorder as McapRecorder
from .recorder import recorder_factory as recorder_factory
from .schemes import dataset_scheme as dataset_scheme
from .schemes import register as register
from .schemes import torchrl_dataset as torchrl_dataset
from .spec import FieldSpec as FieldSpec
from .spec import McapSpec as McapSpec

__all__ = [
    "EmptyEpisodeError",
    "FieldMismatchError",
    "FieldSpec",
    "McapError",
    "McapRecorder",
    "McapSpec",
    "NotMcapError",
    "StaleObservationError",
    "TopicMissingError",
    "TruncatedMcapError",
    "TruncatedMcapWarning",
    "dataset_key",
    "dataset_scheme",
    "expand_paths",
    "read_mcap",
    "read_transitions",
    "recorder_factory",
    "register",
    "torchrl_dataset",
]
