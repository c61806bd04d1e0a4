"""torchrl_aops: Active Offline Policy Selection (A-OPS) for TorchRL.

Pick the best of many offline-trained policies with few online rollouts: a
Gaussian process over the candidates, whose kernel compares the actions they
take on states from the offline data, combines off-policy estimates with the
returns of the rollouts chosen by an acquisition function.
"""

from .acquisition import expected_improvement as expected_improvement
from .acquisition import upper_confidence_bound as upper_confidence_bound
from .checkpoints import Candidate as Candidate
from .checkpoints import CandidateSet as CandidateSet
from .checkpoints import CheckpointSkippedWarning as CheckpointSkippedWarning
from .checkpoints import ScanResult as ScanResult
from .checkpoints import SkippedCheckpoint as SkippedCheckpoint
from .checkpoints import policy_weights_hash as policy_weights_hash
from .checkpoints import resolve_factory as resolve_factory
from .distances import action_distances as action_distances
from .fingerprint import PolicyFingerprint as PolicyFingerprint
from .fqe import FQE as FQE
from .fqe import FQEDivergenceWarning as FQEDivergenceWarning
from .fqe import FQEResult as FQEResult
from .gp import GPPriors as GPPriors
from .gp import PolicyGP as PolicyGP
from .independent import IndependentModel as IndependentModel
from .kernels import PolicyDistanceKernel as PolicyDistanceKernel
from .observations import PolicyObservations as PolicyObservations
from .pipeline import SelectionResult as SelectionResult
from .pipeline import select_checkpoints as select_checkpoints
from .posterior import PolicyPosterior as PolicyPosterior
from .priors import InverseGammaPrior as InverseGammaPrior
from .report import write_report as write_report
from .rollouts import EpisodeResult as EpisodeResult
from .rollouts import RolloutRunner as RolloutRunner
from .rollouts import discounted_return as discounted_return
from .selector import ActivePolicySelector as ActivePolicySelector
from .store import Observation as Observation
from .store import SelectionStore as SelectionStore
from .store import StateCorruptError as StateCorruptError
from .store import StateLockedError as StateLockedError

__all__ = sorted(
    [
        "ActivePolicySelector",
        "Candidate",
        "CandidateSet",
        "CheckpointSkippedWarning",
        "EpisodeResult",
        "FQE",
        "FQEDivergenceWarning",
        "FQEResult",
        "Observation",
        "RolloutRunner",
        "ScanResult",
        "SelectionStore",
        "SkippedCheckpoint",
        "StateCorruptError",
        "StateLockedError",
        "discounted_return",
        "policy_weights_hash",
        "resolve_factory",
        "GPPriors",
        "IndependentModel",
        "InverseGammaPrior",
        "PolicyDistanceKernel",
        "PolicyFingerprint",
        "SelectionResult",
        "select_checkpoints",
        "write_report",
        "PolicyGP",
        "PolicyObservations",
        "PolicyPosterior",
        "action_distances",
        "expected_improvement",
        "upper_confidence_bound",
    ]
)

__version__ = "0.1.0"
