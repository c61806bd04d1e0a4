"""torchrl_aops: Active Offline Policy Selection (A-OPS) for TorchRL.

Pick the best of many offline-trained policies with few online rollouts: a
Gaussian process over the candidates, whose kernel compares the actions they
take on states from the offline data, combines off-policy estimates with the
returns of the rollouts chosen by an acquisition function.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from . import _compat

_compat.install()  # the 0.1 module paths, a lazy finder (no import happens here)

# Each public name and its module. They are imported on first use (PEP 562), so that
# `torchrl-aops status` or `import torchrl_aops.selection` does not pay for torchrl.
_LAZY: dict[str, str] = {
    "PolicyFingerprint": "offline.fingerprint",
    "FQE": "offline.fqe",
    "FQEConfig": "offline.fqe",
    "FQEDivergenceWarning": "offline.fqe",
    "FQEResult": "offline.fqe",
    "ModelBasedConfig": "offline.model_based",
    "ModelBasedOPE": "offline.model_based",
    "ModelBasedResult": "offline.model_based",
    "expected_improvement": "selection.acquisition",
    "upper_confidence_bound": "selection.acquisition",
    "action_distances": "selection.distances",
    "GPPriors": "selection.models.gp",
    "PolicyGP": "selection.models.gp",
    "IndependentModel": "selection.models.independent",
    "PolicyDistanceKernel": "selection.models.kernels",
    "InverseGammaPrior": "selection.models.priors",
    "PolicyObservations": "selection.observations",
    "PolicyPosterior": "selection.posterior",
    "ActivePolicySelector": "selection.selector",
    "SelectorConfig": "selection.config",
    "Candidate": "workflow.checkpoints",
    "CandidateSet": "workflow.checkpoints",
    "CheckpointSkippedWarning": "workflow.checkpoints",
    "ScanResult": "workflow.checkpoints",
    "SkippedCheckpoint": "workflow.checkpoints",
    "policy_weights_hash": "workflow.checkpoints",
    "resolve_factory": "workflow.checkpoints",
    "SelectionResult": "workflow.run.steps",
    "SelectionRun": "workflow.run.steps",
    "select_checkpoints": "workflow.run.front",
    "RunDir": "workflow.rundir",
    "RunOptions": "workflow.settings",
    "RunSettings": "workflow.settings",
    "write_report": "workflow.report",
    "EpisodeResult": "workflow.rollouts",
    "RolloutRunner": "workflow.rollouts",
    "discounted_return": "workflow.rollouts",
    "Observation": "workflow.state.store",
    "SelectionStore": "workflow.state.store",
    "StateCorruptError": "errors",
    "StateLockedError": "errors",
    "AopsError": "errors",
}

if (
    TYPE_CHECKING
):  # for type checkers and IDEs: the same names, eagerly (a test holds them to _LAZY)
    from .errors import AopsError as AopsError
    from .errors import StateCorruptError as StateCorruptError
    from .errors import StateLockedError as StateLockedError
    from .offline.fingerprint import PolicyFingerprint as PolicyFingerprint
    from .offline.fqe import FQE as FQE
    from .offline.fqe import FQEConfig as FQEConfig
    from .offline.fqe import FQEDivergenceWarning as FQEDivergenceWarning
    from .offline.fqe import FQEResult as FQEResult
    from .offline.model_based import ModelBasedConfig as ModelBasedConfig
    from .offline.model_based import ModelBasedOPE as ModelBasedOPE
    from .offline.model_based import ModelBasedResult as ModelBasedResult
    from .selection.acquisition import expected_improvement as expected_improvement
    from .selection.acquisition import upper_confidence_bound as upper_confidence_bound
    from .selection.config import SelectorConfig as SelectorConfig
    from .selection.distances import action_distances as action_distances
    from .selection.models.gp import GPPriors as GPPriors
    from .selection.models.gp import PolicyGP as PolicyGP
    from .selection.models.independent import IndependentModel as IndependentModel
    from .selection.models.kernels import PolicyDistanceKernel as PolicyDistanceKernel
    from .selection.models.priors import InverseGammaPrior as InverseGammaPrior
    from .selection.observations import PolicyObservations as PolicyObservations
    from .selection.posterior import PolicyPosterior as PolicyPosterior
    from .selection.selector import ActivePolicySelector as ActivePolicySelector
    from .workflow.checkpoints import Candidate as Candidate
    from .workflow.checkpoints import CandidateSet as CandidateSet
    from .workflow.checkpoints import CheckpointSkippedWarning as CheckpointSkippedWarning
    from .workflow.checkpoints import ScanResult as ScanResult
    from .workflow.checkpoints import SkippedCheckpoint as SkippedCheckpoint
    from .workflow.checkpoints import policy_weights_hash as policy_weights_hash
    from .workflow.checkpoints import resolve_factory as resolve_factory
    from .workflow.report import write_report as write_report
    from .workflow.rollouts import EpisodeResult as EpisodeResult
    from .workflow.rollouts import RolloutRunner as RolloutRunner
    from .workflow.rollouts import discounted_return as discounted_return
    from .workflow.run.front import select_checkpoints as select_checkpoints
    from .workflow.run.steps import SelectionResult as SelectionResult
    from .workflow.run.steps import SelectionRun as SelectionRun
    from .workflow.rundir import RunDir as RunDir
    from .workflow.settings import RunOptions as RunOptions
    from .workflow.settings import RunSettings as RunSettings
    from .workflow.state.store import Observation as Observation
    from .workflow.state.store import SelectionStore as SelectionStore

__all__ = sorted(_LAZY)  # each public name is written in `_LAZY` (and below, for type checkers)

__version__ = "0.2.0.dev0"


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # once
    return value


def __dir__() -> list[str]:
    # The public names, loaded or not, and the subpackages; not this module's own imports.
    own = {"annotations", "Any", "TYPE_CHECKING", "importlib"}
    return sorted((set(globals()) - own) | set(__all__))
