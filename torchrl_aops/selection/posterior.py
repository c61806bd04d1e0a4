"""A Gaussian posterior over the values of K policies, and the deploy rules read from it."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import torch

from ..errors import ArgumentError, ArgumentTypeError

__all__ = [
    "DEFAULT_TOLERANCE_SHARE",
    "DeployDecision",
    "DeployRule",
    "PolicyPosterior",
    "deploy_decision",
]

DeployRule = Literal["mean", "lcb"]

# The stop's default tolerance: this share of the spread (max - min) of the candidates'
# posterior means. Chosen on the released cartpole_swingup seeds 805-904 (docs/design.md,
# "The stop's tolerance"), the stop at 0.95 within 100 returns: 0.2 fired in 100 of 100 runs,
# 0.97 of its picks within the tolerance; 0.1 fired in 94, 0.936 within (a broken promise);
# 0.05 in 28; exactly the best (0) in none.
DEFAULT_TOLERANCE_SHARE = 0.2


def check_threshold(threshold) -> float:
    """A stop's probability `threshold` as a float in `(0, 1]`, or a ValueError."""
    value = float(threshold)
    if not 0.0 < value <= 1.0:
        raise ArgumentError(f"Expected `threshold` in (0, 1], got {threshold!r}.")
    return value


def check_tolerance(tolerance, name: str = "tolerance") -> float | None:
    """`tolerance` as a float >= 0 (return units), or None (the default rule)."""
    if tolerance is None:
        return None
    if (
        isinstance(tolerance, bool)
        or not isinstance(tolerance, (int, float))
        or not math.isfinite(tolerance)
        or tolerance < 0
    ):
        raise ArgumentError(
            f"Expected `{name}` to be a finite number >= 0 (in return units) or None, "
            f"got {tolerance!r}."
        )
    return float(tolerance)


def _confidence(confidence: float, name: str = "confidence") -> float:
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)):
        raise ArgumentTypeError(f"Expected `{name}` to be a float in (0, 1), got {confidence!r}.")
    if not 0.0 < float(confidence) < 1.0:
        raise ArgumentError(f"Expected `{name}` in (0, 1), got {confidence!r}.")
    return float(confidence)


def _rule(rule: str) -> DeployRule:
    if rule == "mean":
        return "mean"
    if rule == "lcb":
        return "lcb"
    raise ArgumentError(f"Expected `rule` in ('mean', 'lcb'), got {rule!r}.")


@dataclass(frozen=True)
class DeployDecision:
    """What a deploy rule with a bar to clear decided (:meth:`PolicyPosterior.must_beat`).

    Attributes:
        candidate: the policy to deploy, or `None` when none clears the bar.
        value: the bar (`--must-beat`): the value a deployed policy must exceed.
        confidence: the posterior probability it must exceed it with (`--confidence`).
        rule: how the candidate is chosen among those that qualify (`"mean"` or `"lcb"`).
        probability_above: `(K,)` posterior P(value_k > `value`) of every policy.
        expected_regret: posterior expected regret of the decision against the best
            of the policies and the bar, `E[max(max_j mu_j, value) - mu_candidate]`
            (with `value` in place of `mu_candidate` when none is deployed).
    """

    candidate: int | None
    value: float
    confidence: float
    rule: str
    probability_above: torch.Tensor
    expected_regret: float

    @property
    def qualifies(self) -> bool:
        """Whether a candidate clears the bar (what a CI gate checks)."""
        return self.candidate is not None


def _finite(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ArgumentError(f"Expected `{name}` to be a finite number, got {value!r}.")
    return float(value)


class PolicyPosterior:
    """Joint Gaussian belief over the policy values `mu`.

    Args:
        mean: `(K,)` posterior mean.
        covariance: `(K, K)` posterior covariance, or None with `covariance_fn`.
        variance: `(K,)` its diagonal, if known without the full matrix.
        covariance_fn: computes the covariance on first use (the GP's full
            covariance costs an extra `O(K^3)` product that UCB never needs).
    """

    def __init__(
        self,
        mean: torch.Tensor,
        covariance: torch.Tensor | None = None,
        *,
        variance: torch.Tensor | None = None,
        covariance_fn: Callable[[], torch.Tensor] | None = None,
    ):
        if covariance is None and (covariance_fn is None or variance is None):
            raise ArgumentError(
                "PolicyPosterior needs `covariance`, or `variance` and `covariance_fn`."
            )
        self.mean = mean
        self._covariance = covariance
        self._variance = variance
        self._covariance_fn = covariance_fn

    @property
    def covariance(self) -> torch.Tensor:
        if self._covariance is None:
            assert self._covariance_fn is not None  # __init__ requires one of the two
            self._covariance = self._covariance_fn()
        return self._covariance

    @property
    def num_policies(self) -> int:
        return self.mean.shape[0]

    @property
    def variance(self) -> torch.Tensor:
        if self._variance is not None:
            return self._variance.clamp_min(0.0)
        return self.covariance.diagonal().clamp_min(0.0)

    @property
    def std(self) -> torch.Tensor:
        return self.variance.sqrt()

    def _scale_tril(self) -> torch.Tensor:
        cov = 0.5 * (self.covariance + self.covariance.T)
        scale = float(cov.diagonal().abs().max().clamp_min(1e-300))
        eye = torch.eye(cov.shape[0], dtype=cov.dtype)
        for jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4):
            chol, info = torch.linalg.cholesky_ex(cov + jitter * scale * eye)
            if int(info) == 0:
                return chol
        # Indefinite beyond jitter: fall back to the eigen-decomposition.
        evals, evecs = torch.linalg.eigh(cov)
        return evecs * evals.clamp_min(0.0).sqrt()

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw `(num_samples, K)` joint samples of the policy values."""
        eps = torch.randn(
            num_samples, self.num_policies, dtype=self.mean.dtype, generator=generator
        )
        return self.mean + eps @ self._scale_tril().T

    def probability_best(
        self, num_samples: int = 4096, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """`(K,)` posterior probability that each policy has the highest value."""
        return _share_best(self.sample(num_samples, generator))

    def expected_regret(
        self, k: int, num_samples: int = 4096, generator: torch.Generator | None = None
    ) -> float:
        """Posterior expected simple regret `E[max_j mu_j - mu_k]` of choosing `k`."""
        return _regret(self.sample(num_samples, generator), k)

    def probability_best_and_regret(
        self, k: int, num_samples: int = 4096, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, float]:
        """:meth:`probability_best` and :meth:`expected_regret` of `k` from one set of samples."""
        s = self.sample(num_samples, generator)
        return _share_best(s), _regret(s, k)

    def default_tolerance(self) -> float:
        """The stop's default tolerance: :data:`DEFAULT_TOLERANCE_SHARE` of the spread
        `max - min` of the posterior means (return units).

        Examples:
            >>> PolicyPosterior(torch.tensor([0.0, 10.0, 4.0]), torch.eye(3)).default_tolerance()
            2.0
        """
        return DEFAULT_TOLERANCE_SHARE * float(self.mean.max() - self.mean.min())

    def probability_good(
        self,
        k: int,
        tolerance: float | None = None,
        num_samples: int = 4096,
        generator: torch.Generator | None = None,
        *,
        samples: torch.Tensor | None = None,
    ) -> float:
        """Posterior `P(max_j mu_j - mu_k <= tolerance)`: that `k` is within `tolerance` of
        the best (`tolerance=0`: that it is the best; None: :meth:`default_tolerance`).

        `samples`: `(S, K)` joint samples already drawn (else `num_samples` from `generator`).
        """
        tol = check_tolerance(tolerance)
        tol = self.default_tolerance() if tol is None else tol
        s = self.sample(num_samples, generator) if samples is None else samples
        return float(((s.max(-1).values - s[:, k]) <= tol).to(s.dtype).mean())

    # ------------------------------------------------------------------ deploy rules
    def lower_bound(self, confidence: float = 0.95) -> torch.Tensor:
        """`(K,)` one-sided lower confidence bound `mean - z * std`, `z = Phi^-1(confidence)`.

        Each policy's value exceeds its bound with posterior probability `confidence`.

        Examples:
            >>> var = torch.tensor([0.0, 4.0])
            >>> post = PolicyPosterior(torch.tensor([1.0, 2.0]), torch.diag(var))
            >>> post.lower_bound(0.5).tolist(), round(float(post.lower_bound(0.975)[1]), 3)
            ([1.0, 2.0], -1.92)
        """
        z = float(torch.special.ndtri(torch.tensor(_confidence(confidence), dtype=torch.float64)))
        return self.mean - z * self.std

    def deploy(self, rule: DeployRule = "mean", *, confidence: float = 0.95) -> int:
        """The policy to deploy: the arg-max of the posterior mean (`"mean"`, the paper's
        choice) or of the lower confidence bound (`"lcb"`, a cautious deploy that
        prefers a well-measured policy to a promising but uncertain one).

        Examples:
            >>> var = torch.tensor([0.0, 4.0])
            >>> post = PolicyPosterior(torch.tensor([1.0, 2.0]), torch.diag(var))
            >>> post.deploy("mean"), post.deploy("lcb", confidence=0.95)
            (1, 0)
        """
        if _rule(rule) == "mean":
            return int(self.mean.argmax())
        return int(self.lower_bound(confidence).argmax())

    def probability_above(self, value: float) -> torch.Tensor:
        """`(K,)` posterior probability `P(mu_k > value) = Phi((mean_k - value) / std_k)`.

        A policy known exactly (std 0) has probability 1 above a smaller value, else 0.

        Examples:
            >>> var = torch.tensor([1.0, 0.0])
            >>> post = PolicyPosterior(torch.tensor([0.0, 3.0]), torch.diag(var))
            >>> post.probability_above(0.0).tolist()
            [0.5, 1.0]
        """
        value = _finite(value, "value")
        std, gap = self.std, self.mean - value
        exact = (gap > 0).to(self.mean.dtype)
        safe = torch.where(std > 0, std, torch.ones_like(std))
        return torch.where(std > 0, torch.special.ndtr(gap / safe), exact)

    def must_beat(
        self,
        value: float,
        confidence: float,
        *,
        rule: DeployRule = "mean",
        num_samples: int = 4096,
        generator: torch.Generator | None = None,
    ) -> DeployDecision:
        """Deploy only a policy whose value exceeds `value` with probability >= `confidence`.

        Among the policies that qualify, `rule` chooses (the highest posterior
        mean, or the highest lower bound at `confidence`); when none does, the
        decision is to deploy none (`candidate is None`), which a gate reports
        as a failure. The expected regret is estimated from `num_samples`
        joint posterior samples (see :class:`DeployDecision`).

        Args:
            value: the bar, e.g. the value of the policy in production.
            confidence: in (0, 1).

        Keyword Args:
            rule: `"mean"` or `"lcb"`.
            num_samples: joint samples for the expected regret.
            generator: their random generator.

        Returns:
            A :class:`DeployDecision`.

        Examples:
            >>> var = torch.tensor([0.01, 4.0])
            >>> post = PolicyPosterior(torch.tensor([1.0, 2.0]), torch.diag(var))
            >>> post.must_beat(0.5, 0.9).candidate, post.must_beat(1.5, 0.9).candidate
            (0, None)
        """
        confidence, rule = _confidence(confidence), _rule(rule)
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ArgumentError(
                f"Expected `num_samples` to be a positive int, got {num_samples!r}."
            )
        above = self.probability_above(value)
        qualified = above >= confidence
        candidate = None
        if bool(qualified.any()):
            score = self.mean if rule == "mean" else self.lower_bound(confidence)
            candidate = int(
                torch.where(qualified, score, torch.full_like(score, -math.inf)).argmax()
            )
        s = self.sample(num_samples, generator)
        best = s.max(-1).values.clamp_min(float(value))
        chosen = s[:, candidate] if candidate is not None else torch.full_like(best, float(value))
        return DeployDecision(
            candidate=candidate,
            value=float(value),
            confidence=confidence,
            rule=rule,
            probability_above=above,
            expected_regret=float((best - chosen).mean()),
        )

    def pick(
        self, rule: DeployRule = "mean", *, must_beat: float | None = None, confidence: float = 0.95
    ) -> int | None:
        """The candidate `rule` deploys, among those that clear `must_beat` when given
        (`None`: none does)."""
        rule, confidence = _rule(rule), _confidence(confidence)
        score = self.mean if rule == "mean" else self.lower_bound(confidence)
        if must_beat is not None:
            qualified = self.probability_above(must_beat) >= confidence
            if not bool(qualified.any()):
                return None
            score = torch.where(qualified, score, torch.full_like(score, -math.inf))
        return int(score.argmax())

    def stop_reason(
        self,
        threshold: float,
        *,
        tolerance: float | None = None,
        rule: DeployRule = "mean",
        must_beat: float | None = None,
        confidence: float = 0.95,
        num_samples: int = 4096,
        generator: torch.Generator | None = None,
        probability_best: torch.Tensor | None = None,
        samples: torch.Tensor | None = None,
    ) -> str | None:
        """Why rolling out may stop now, by the deploy rule, or `None` to go on.

        - `"confident"`: the candidate `rule` deploys (among those that clear
          `must_beat`, when given) is within `tolerance` of the best with probability
          >= `threshold`, `P(max_j mu_j - mu_pick <= tolerance) >= threshold`
          (:meth:`probability_good`; `tolerance=None`: :meth:`default_tolerance`;
          `0`: that it is exactly the best, which near-ties make slow to certify);
        - `"none_qualifies"` (only with `must_beat`): no candidate clears the bar and
          each is below it with probability >= `threshold`, so no episode is likely
          to change the answer "deploy none".

        A candidate clears the bar when `P(value > must_beat) >= confidence`
        (:meth:`must_beat`); while some might but none does yet, the run goes on.
        `samples`: `(S, K)` joint samples already drawn; `probability_best`: with
        `tolerance=0`, the `(K,)` :meth:`probability_best` already drawn (else
        `num_samples` are drawn from `generator`).

        Examples:
            >>> var = torch.tensor([0.01, 0.01])
            >>> post = PolicyPosterior(torch.tensor([0.0, 5.0]), torch.diag(var))
            >>> post.stop_reason(0.9), post.stop_reason(0.9, must_beat=9.0)
            ('confident', 'none_qualifies')
            >>> post.stop_reason(0.9, must_beat=5.0) is None  # P(above) 0.5: not yet known
            True
            >>> near = PolicyPosterior(torch.tensor([5.0, 5.1]), torch.diag(var))
            >>> near.stop_reason(0.9, tolerance=0.0), near.stop_reason(0.9, tolerance=0.5)
            (None, 'confident')
        """
        threshold, tol = check_threshold(threshold), check_tolerance(tolerance)
        pick = self.pick(rule, must_beat=must_beat, confidence=confidence)
        if pick is None:
            assert must_beat is not None
            above = self.probability_above(must_beat)
            return "none_qualifies" if float(above.max()) <= 1.0 - threshold else None
        if tol == 0.0 and samples is None and probability_best is not None:
            held = float(probability_best[pick])
        else:
            if samples is None:
                samples = self.sample(num_samples, generator)
            held = self.probability_good(pick, tol, samples=samples)
        return "confident" if held >= threshold else None


def _share_best(samples: torch.Tensor) -> torch.Tensor:
    """`(K,)` share of the `(S, K)` joint samples in which each policy is the highest."""
    counts = torch.bincount(samples.argmax(-1), minlength=samples.shape[-1])
    return counts.to(samples.dtype) / samples.shape[0]


def _regret(samples: torch.Tensor, k: int) -> float:
    """Mean over the `(S, K)` joint samples of the best value minus policy `k`'s."""
    return float((samples.max(-1).values - samples[:, k]).mean())


class _Decides(Protocol):
    """What :func:`deploy_decision` reads of a selector (an `ActivePolicySelector`)."""

    @property
    def names(self) -> list[str]: ...

    def recommend(self) -> int: ...

    def expected_regret(self) -> float: ...

    def joint_posterior(self) -> PolicyPosterior: ...


def deploy_decision(
    selector: _Decides,
    *,
    rule: DeployRule = "mean",
    must_beat: float | None = None,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """What the deploy rule decides on the posterior now (`report.json`'s `metadata.deploy`).

    The run decides with it when it finishes, `report` when it rewrites a report from the
    saved state, and the Trainer hook at each snapshot: one rule, written once, beside the
    :class:`DeployDecision` it reads.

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
        >>> from torchrl_aops import ActivePolicySelector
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
        k = post.deploy(rule, confidence=confidence)
        regret, above = post.expected_regret(k, generator=gen), None
    else:
        d = selector.joint_posterior().must_beat(
            must_beat,
            confidence,
            rule=rule,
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
