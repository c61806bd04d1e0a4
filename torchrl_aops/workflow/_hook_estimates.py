"""The Trainer hook's offline estimates of one snapshot: each OPE source, and its trust feature.

FQE is refitted at each snapshot, warm-started from the last critic; the model-based
estimate's ensemble is trained once, on the buffer at the first snapshot, and each later
snapshot is only rolled out in it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from .ope_sources import sources_of

if TYPE_CHECKING:
    from concurrent.futures import Future, ThreadPoolExecutor

    from tensordict import TensorDictBase

    from ..offline.fingerprint import PolicyFingerprint
    from ..offline.fqe import FQEResult
    from ..selection.selector import ActivePolicySelector
    from .settings import RunSettings


class SnapshotEstimates:
    """The estimating methods of :class:`~torchrl_aops.workflow.hook.ActivePolicySelectorHook`.

    A part of the hook, not a hook: it uses the hook's settings, buffer and fingerprint.
    """

    # The hook's (set by `ActivePolicySelectorHook.__init__`).
    _settings: RunSettings
    gamma: float
    seed: int
    replay_buffer: Any
    fqe_kwargs: dict[str, Any] | None
    _fingerprint: PolicyFingerprint | None  # fitted at the first snapshot
    _behaviour: torch.Tensor | None  # the data's actions on the fingerprint states
    # The last critic, to warm-start the next (a TensorDict when read from a state_dict).
    _fqe_result: FQEResult | TensorDictBase | None
    _ensemble: TensorDictBase | None  # the model estimate's, once trained
    selector: ActivePolicySelector | None
    # A snapshot whose estimates train in `_pool` (`estimate_in_background`), and their future.
    _pending: tuple[int, Future[tuple[list[float], list[float], float]]] | None
    _pool: ThreadPoolExecutor | None

    def _estimates(self, policy: nn.Module) -> tuple[list[float], list[float], float]:
        """The snapshot's value and stderr by each source of `ope` (nan and 0 for none),
        and the model's disagreement along its rollouts (nan without the model)."""
        values, errs, diagnostics = [], [], {}
        for source in sources_of(self._settings.ope):
            value, err, found = source.hook_estimate()(self, policy)
            values.append(value)
            errs.append(err)
            diagnostics.update(found)
        return values, errs, diagnostics.get("disagreement", math.nan)

    def _start_estimates(self, k: int, policy: nn.Module) -> None:
        """Train snapshot `k`'s estimates in a thread of this process (the trainer goes on);
        they join the selector at the next step (:meth:`_join_estimates`)."""
        import concurrent.futures as cf

        if self._pool is None:
            self._pool = cf.ThreadPoolExecutor(1, thread_name_prefix="aops-hook-ope")
        self._pending = (k, self._pool.submit(self._estimates, policy))

    def _join_estimates(self) -> None:
        """The pending snapshot's estimates into the selector, waiting for them."""
        if self._pending is None:
            return
        (k, future), self._pending = self._pending, None
        values, errs, _ = future.result()
        assert self.selector is not None  # a pending snapshot is in it
        self.selector.set_ope(k, values, ope_stderr=errs)

    def _model(self, policy: nn.Module) -> tuple[float, float, dict[str, float]]:
        from ..offline.model_based import ModelBasedConfig, ModelBasedOPE

        model = {"progress": False, **self._settings.model}
        config = ModelBasedConfig(**{**model, "gamma": self.gamma, "seed": self.seed})
        result = ModelBasedOPE([policy], config).fit(self.replay_buffer, ensemble=self._ensemble)
        if self._ensemble is None:
            self._ensemble = result.model
        value, err = float(result.value[0]), float(result.stderr[0])
        if not math.isfinite(value):
            return math.nan, 0.0, {"disagreement": math.nan}
        err = err if math.isfinite(err) else 0.0
        return value, err, {"disagreement": float(result.disagreement[0])}

    def _fqe(self, policy: nn.Module) -> tuple[float, float, dict[str, float]]:
        if self.fqe_kwargs is None:
            return math.nan, 0.0, {}
        from ..offline.fqe import FQE

        kwargs = {"progress": False, "seed": self.seed, **self.fqe_kwargs}
        fqe = FQE([policy], gamma=self.gamma, **kwargs)
        init: dict[str, Any] = (
            {} if self._fqe_result is None else {"init_from": self._fqe_result, "init_index": [0]}
        )
        result = fqe.fit(self.replay_buffer, **init)
        # Keep only the last critic: the next snapshot warm-starts from it.
        self._fqe_result = result
        value, err = float(result.value[0]), float(result.stderr[0])
        if not math.isfinite(value):
            return math.nan, 0.0, {}
        return value, err if math.isfinite(err) else 0.0, {}

    def _support(self, value: float, actions: torch.Tensor, disagreement: float) -> float | None:
        """The snapshot's distance from the data (`trust_feature`; `value` is the first
        source's), or `None` without a `"support"` kind of `ope_trust`."""
        if not self._settings.uses_support:
            return None
        if self._settings.trust_feature == "disagreement":  # none where the rollout diverged:
            return disagreement if math.isfinite(disagreement) else 0.0  # and no estimate
        from ..offline.support import behaviour_actions, support_distances
        from ._cache import support_feature

        if self._settings.trust_feature == "excess":
            ope = torch.tensor([value], dtype=torch.float64)
            return float(support_feature("excess", ope=ope, data=self.replay_buffer,
                                         gamma=self.gamma)[0])  # fmt: skip
        fingerprint = self._fingerprint
        assert fingerprint is not None
        if self._behaviour is None:  # the buffer may be overwritten later: read them now
            self._behaviour = behaviour_actions(fingerprint, self.replay_buffer)
        distance = support_distances(actions[None], self._behaviour, scale=fingerprint.action_scale)
        return float(distance[0])
