"""Settings and result types of the batched FQE fit (private helper of :mod:`.fqe`).

:class:`FQEConfig` is everything :func:`._fqe_train.fit_batched` reads, so the
training loop never reaches back into the :class:`~torchrl_aops.offline.fqe.FQE`
object; `fqe.py` and `_fqe_train.py` both import from here and not from each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["FQEConfig", "FQEDivergenceWarning", "FQEResult"]


@dataclass(frozen=True)
class FQEConfig:
    """The settings of one batched FQE fit (see :class:`~torchrl_aops.offline.fqe.FQE`).

    `min_steps` is resolved (an int) and `progress` is a bool.
    """

    gamma: float
    num_steps: int
    batch_size: int
    lr: float
    hidden_sizes: tuple[int, ...]
    tau: float
    target_update: Literal["soft", "hard"]
    hard_update_period: int
    loss: Literal["l2", "huber"]
    huber_delta: float
    num_bootstrap: int
    bootstrap_weights: Literal["poisson", "exponential"]
    holdout_fraction: float
    early_stopping: bool
    eval_every: int
    patience: int
    early_stopping_tol: float
    min_steps: int
    divergence_slack: float
    lstd_every: int | None
    lstd_samples: int
    lstd_ridge: float
    normalize_observations: bool
    normalize_rewards: bool
    critics_per_block: int | None
    seed: int
    device: torch.device | None
    progress: bool


class FQEDivergenceWarning(RuntimeWarning):
    """FQE diverged for some policies; their `value` is nan (see `FQEResult.messages`)."""


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


# Stream tags for _seed(seed, tag, ...): changing one never shifts another.
_SPLIT, _BATCHES, _BOOT, _INIT, _SAMPLE_NEXT, _SAMPLE_INIT, _LSTD = range(7)


@dataclass
class FQEResult:
    """Value estimates of `K` policies from :meth:`FQE.fit`.

    Attributes:
        value: `(K,)` estimated expected discounted return from the initial
            states, the mean over the bootstrap members; nan where diverged.
        stderr: `(K,)` standard deviation over the `B` bootstrap members of
            their value estimates (unbiased, `B - 1` in the denominator). Each
            member trains on a Poisson(1) (or exponential) reweighting of the
            transitions from its own initialisation, so this measures the
            spread of one member's estimate due to finite data and critic
            training noise, estimated from `B` values (with the default
            `B = 3`, itself noisy). It does not include the spread across FQE
            seeds beyond that (minibatch order, held-out split) nor FQE's bias
            (function approximation, too few Bellman backups, policies that go
            where the data does not): on the 24 snapshots of the cartpole
            swingup zoo, 42-62% of the errors were within 1 stderr and 75-92%
            within 2 (nominal 68% and 95%; `docs/benchmarks.md`). nan when
            `B == 1` or diverged.
        diverged: `(K,)` bool, True where the critic produced nan/inf or a
            value outside the range the rewards allow.
        messages: `K` human-readable lines, one per policy.
        member_values: `(K, B)` value estimate of every bootstrap member.
        num_steps: `(K,)` gradient steps each policy's critics were trained
            for (fewer than asked when early stopping or divergence hit).
        td_error: `(K,)` root-mean-square held-out TD error in reward units at
            the last evaluation (nan without a held-out set).
        critic: `[K, B]` TensorDict of the critics' parameters (normalised
            inputs and rewards; see `normalization`), for warm starts.
        normalization: TensorDict of the input and reward normalisation.
    """

    value: torch.Tensor
    stderr: torch.Tensor
    diverged: torch.Tensor
    messages: list[str]
    member_values: torch.Tensor
    num_steps: torch.Tensor
    td_error: torch.Tensor
    critic: TensorDictBase = field(repr=False)
    normalization: TensorDictBase = field(repr=False)

    def state_dict(self) -> TensorDictBase:
        """Critic parameters and normalisation, accepted by `fit(init_from=...)`."""
        return TensorDict(critic=self.critic, normalization=self.normalization)
