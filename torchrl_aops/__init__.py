"""torchrl_aops: Active Offline Policy Selection (A-OPS) for TorchRL.

Pick the best of many offline-trained policies with few online rollouts: a
Gaussian process over the candidates, whose kernel compares the actions they
take on states from the offline data, combines off-policy estimates with the
returns of the rollouts chosen by an acquisition function.
"""


from .acquisition import expected_improvement as expected_improvement
from .acquisition import upper_confidence_bound as upper_confidence_bound
from .distances import action_distances as action_distances
from .gp import GPPriors as GPPriors
from .gp import PolicyGP as PolicyGP
from .independent import IndependentModel as IndependentModel
from .kernels import PolicyDistanceKernel as PolicyDistanceKernel
from .observations import PolicyObservations as PolicyObservations
from .posterior import PolicyPosterior as PolicyPosterior
from .priors import InverseGammaPrior as InverseGammaPrior
from .selector import ActivePolicySelector as ActivePolicySelector

__all__ = sorted(
    [
        "ActivePolicySelector",
        "GPPriors",
        "IndependentModel",
        "InverseGammaPrior",
        "PolicyDistanceKernel",
        "PolicyGP",
        "PolicyObservations",
        "PolicyPosterior",
        "action_distances",
        "expected_improvement",
        "upper_confidence_bound",
    ]
)

__version__ = "0.1.0"
