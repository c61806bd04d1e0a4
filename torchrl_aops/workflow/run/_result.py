"""What a selection run returns (:meth:`~torchrl_aops.workflow.run.steps.SelectionRun.finish`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ...selection.selector import ActivePolicySelector
    from ..checkpoints import Candidate


@dataclass
class SelectionResult:
    """Outcome of a selection run (:meth:`SelectionRun.finish`, :func:`select_checkpoints`).

    Attributes:
        recommended: id of the recommended candidate.
        recommended_path: absolute path of its checkpoint.
        recommended_index: its index among the candidates.
        posterior_mean: posterior mean of its value.
        posterior_std: posterior standard deviation of its value.
        probability_best: posterior probability that it is the best candidate.
        num_rollouts: returns in the log (at most `budget`).
        stopped_early: whether `stop_when_confident` ended the loop.
        stop_reason: why it ended early: `"confident"` (the deploy rule's candidate is
            within the tolerance of the best with that probability) or `"none_qualifies"`
            (with `must_beat`: every candidate is below the bar with that probability);
            `None` when it did not.
        candidates: the candidates, in selector order.
        skipped: `"path: reason"` of each checkpoint that could not be used.
        report_path: the written `report.json`.
        timings: seconds spent per stage in this call.
        selector: the selector, with every return observed.
        report: the content of `report.json`; `report["candidates"][k]` is candidate `k`'s
            row (its OPE value and error, posterior, returns), in selector order.
        decision: the deploy rule's decision (:func:`deploy_decision`: `rule`, `must_beat`,
            `confidence`, `candidate`, `name`, `qualifies`, `expected_regret`,
            `probability_above` per candidate); with
            `must_beat` and no candidate that clears it, `recommended`,
            `recommended_path` and `recommended_index` are `None` and the posterior
            fields describe the arg-max of the posterior mean.
    """

    recommended: str | None
    recommended_path: Path | None
    recommended_index: int | None
    posterior_mean: float
    posterior_std: float
    probability_best: float
    num_rollouts: int
    stopped_early: bool
    candidates: tuple[Candidate, ...]
    skipped: tuple[str, ...]
    report_path: Path
    timings: dict[str, float] = field(default_factory=dict)
    selector: ActivePolicySelector | None = field(default=None, repr=False)
    report: dict[str, Any] = field(default_factory=dict, repr=False)
    decision: dict[str, Any] = field(default_factory=dict)
    stop_reason: str | None = None
