"""Policy zoos with ground truth, and the training that makes them.

- :mod:`~torchrl_aops.integrations.zoo.snapshots`: the zoos of online-training
  snapshots (``"cartpole_swingup"``, TD3; ``"cartpole_v1"``, DQN), the
  :class:`Zoo` container, the zoo cache (:func:`default_zoo_dir`);
- :mod:`~torchrl_aops.integrations.zoo.offline`: the offline-trained cartpole
  swingup zoos (TD3+BC, IQL, behaviour cloning on one fixed dataset);
- :mod:`~torchrl_aops.integrations.zoo.suite`: offline-trained zoos on a table of
  tasks (dm-control and a discrete gymnasium task), the suite of ``benchmarks/suite.py``;
- :mod:`~torchrl_aops.integrations.zoo.versions`: the library versions a cached zoo was
  built with (a zoo is reused only under them) and the checkout's lock.

Everything public is importable from here (``from torchrl_aops.integrations.zoo
import get_zoo, get_offline_zoo``). Version 0.2 gathered the zoo modules here;
the old paths ``torchrl_aops.integrations.offline_zoo``, ``._zoo_training`` and
``._offline_training`` still import, with a ``DeprecationWarning``, until 0.3.
"""

from .offline import NOISY_OFFLINE_ZOO_NAME as NOISY_OFFLINE_ZOO_NAME
from .offline import OFFLINE_ZOO_NAME as OFFLINE_ZOO_NAME
from .offline import OfflineZooConfig as OfflineZooConfig
from .offline import OfflineZooVariant as OfflineZooVariant
from .offline import Perturbation as Perturbation
from .offline import build_offline_zoo as build_offline_zoo
from .offline import get_offline_zoo as get_offline_zoo
from .offline import load_offline_zoo as load_offline_zoo
from .snapshots import ALL_ZOO_NAMES as ALL_ZOO_NAMES
from .snapshots import CACHE_ENV_VAR as CACHE_ENV_VAR
from .snapshots import GAMMA as GAMMA
from .snapshots import ZOO_NAMES as ZOO_NAMES
from .snapshots import Zoo as Zoo
from .snapshots import assemble_zoo as assemble_zoo
from .snapshots import build_zoo as build_zoo
from .snapshots import default_zoo_dir as default_zoo_dir
from .snapshots import get_zoo as get_zoo
from .snapshots import load_zoo as load_zoo
from .snapshots import make_policy as make_policy
from .snapshots import make_zoo_env as make_zoo_env
from .snapshots import read_zoo_meta as read_zoo_meta
from .suite import CHOOSING_SET as CHOOSING_SET
from .suite import HELD_OUT as HELD_OUT
from .suite import SUITE as SUITE
from .suite import SuiteTask as SuiteTask
from .suite import build_suite_zoo as build_suite_zoo
from .suite import get_suite_zoo as get_suite_zoo
from .suite import load_suite_zoo as load_suite_zoo
from .versions import KEYED_LIBRARIES as KEYED_LIBRARIES
from .versions import LOCK_FILE as LOCK_FILE
from .versions import RECORDED_LIBRARIES as RECORDED_LIBRARIES
from .versions import cache_is_current as cache_is_current
from .versions import check_zoo_versions as check_zoo_versions
from .versions import installed_versions as installed_versions
from .versions import locked_versions as locked_versions
from .versions import normalise as normalise
from .versions import read_lock as read_lock

__all__ = [
    "ALL_ZOO_NAMES",
    "CACHE_ENV_VAR",
    "CHOOSING_SET",
    "GAMMA",
    "HELD_OUT",
    "KEYED_LIBRARIES",
    "LOCK_FILE",
    "NOISY_OFFLINE_ZOO_NAME",
    "OFFLINE_ZOO_NAME",
    "OfflineZooConfig",
    "OfflineZooVariant",
    "Perturbation",
    "RECORDED_LIBRARIES",
    "SUITE",
    "SuiteTask",
    "ZOO_NAMES",
    "Zoo",
    "assemble_zoo",
    "build_offline_zoo",
    "build_suite_zoo",
    "build_zoo",
    "cache_is_current",
    "check_zoo_versions",
    "default_zoo_dir",
    "get_offline_zoo",
    "get_suite_zoo",
    "get_zoo",
    "installed_versions",
    "load_offline_zoo",
    "load_suite_zoo",
    "load_zoo",
    "locked_versions",
    "make_policy",
    "make_zoo_env",
    "normalise",
    "read_lock",
    "read_zoo_meta",
]
