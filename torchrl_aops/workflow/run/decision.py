"""What the deploy rule decides on a posterior now (`report.json`'s `metadata.deploy`).

The run decides with it when it finishes, `report` when it rewrites a report from the
saved state, and the Trainer hook at each snapshot: one rule, written once.
"""

from __future__ import annotations

from typing import Any

import torch

from ...selection.selector import ActivePolicySelector

__all__ = ["deploy_decision"]


def deploy_decision(
    selector: ActivePolicySelector,
    *,
    rule: str = "mean",
    must_beat: float | None = None,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """What the deploy rule decides on the posterior now (`report.json`'s `metadata.deploy`).

    Args:
        selector: the selector, with its returns observed.

    Keyword Args:
        rule: `"mean"` (the arg-max of the posterior mean) or `"lcb"` (of the lower bound).
        must_beat: the bar a deployed candidate must clear with probability `confidence`.
        confidence: the probability of `"lcb"` and of `must_beat`.
        seed: seeds the joint samples of the expected regret (the run's seed, so a report
            rewritten later from the saved state decides the same).

    Returns:
        `rule`, `must_beat`, `confidence`; `candidate` (its index, `None` when none clears
        the bar), `name`, `qualifies`, `expected_regret` (of the decision; against the best
        of the candidates and the bar with `must_beat`) and `probability_above` (per
        candidate, in selector order; `None` without a bar).

    Examples:
        >>> sel = ActivePolicySelector([[0.0, 1.0], [1.0, 0.0]], ope=[1.0, 2.0], names=["a", "b"])
        >>> d = deploy_decision(sel, must_beat=1e6)
        >>> d["candidate"], d["qualifies"], len(d["probability_above"])
        (None, False, 2)
    """
    out: dict[str, Any] = {"rule": rule, "must_beat": must_beat, "confidence": confidence}
    gen = torch.Generator().manual_seed(int(seed))  # the selector's stream is left alone
    if rule == "mean" and must_beat is None:  # the paper's rule
        k: int | None = selector.recommend()
        regret, above = selector.expected_regret(), None
    elif must_beat is None:
        post = selector.joint_posterior()
        k = post.deploy(rule, confidence=confidence)  # type: ignore[arg-type]
        regret, above = post.expected_regret(k, generator=gen), None
    else:
        d = selector.joint_posterior().must_beat(
            must_beat,
            confidence,
            rule=rule,  # type: ignore[arg-type]
            generator=gen,
        )
        k, regret = d.candidate, d.expected_regret
        above = [float(p) for p in d.probability_above]
    return {
        **out,
        "candidate": k,
        "name": None if k is None else selector.names[k],
        "qualifies": k is not None,
        "expected_regret": float(regret),
        "probability_above": above,
    }
