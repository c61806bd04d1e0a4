"""What the posterior says about the choice: P(best), regret, the stop rules.

The statistics of :class:`~torchrl_aops.selection.selector.ActivePolicySelector` read
from one set of joint samples per posterior (the selector's own sample stream, kept
between reads), and the anytime-valid confidence sequences on the returns.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from ..errors import ArgumentError
from .anytime import anytime_stop_reason, check_bounds, confidence_sequences
from .posterior import PolicyPosterior, check_threshold, check_tolerance


class SelectorStatistics:
    """The statistics methods of :class:`~torchrl_aops.selection.selector.ActivePolicySelector`.

    A part of the selector, not a selector: it reads the selector's posterior, its
    returns and its kept joint samples.
    """

    if TYPE_CHECKING:  # the selector's, which these methods read
        _history: list[tuple[int, float]]

        @property
        def num_policies(self) -> int: ...

        def index(self, policy: int | str) -> int: ...

        def recommend(self) -> int: ...

        def _current_posterior(self) -> PolicyPosterior: ...

        def _samples(self, num_samples: int) -> torch.Tensor: ...

        def _draw(
            self, num_samples: int
        ) -> tuple[PolicyPosterior, int, torch.Tensor, float, torch.Tensor | None]: ...

    def probability_best(self, num_samples: int = 4096) -> torch.Tensor:
        """`(K,)` posterior probability that each policy is the best, from joint samples."""
        return self.probability_best_and_regret(num_samples)[0].clone()

    def tolerance(self) -> float:
        """The stop's default tolerance now, in return units: a share
        (:data:`~torchrl_aops.selection.posterior.DEFAULT_TOLERANCE_SHARE`, 0.2) of the
        spread `max - min` of the candidates' posterior means."""
        return self._current_posterior().default_tolerance()

    def probability_good(
        self, tolerance: float | None = None, *, policy: int | str | None = None,
        num_samples: int = 4096,
    ) -> float:  # fmt: skip
        """Posterior probability that `policy` (default: the recommendation) is within
        `tolerance` of the best (None: :meth:`tolerance`; 0: that it is the best), from
        the same joint samples as :meth:`probability_best_and_regret`."""
        k = self.recommend() if policy is None else self.index(policy)
        return self._current_posterior().probability_good(
            k, tolerance, samples=self._samples(num_samples)
        )

    def confidence_sequences(
        self, return_bounds: tuple[float, float], confidence: float = 0.95
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`(K,)` lower and upper ends of each candidate's anytime-valid interval on its mean
        return, jointly valid with probability `confidence` at every time
        (:func:`~torchrl_aops.selection.anytime.confidence_sequences`; they read the
        returns only, not the model). `return_bounds`: `(low, high)` no episode goes beyond."""
        return confidence_sequences(self._history, self.num_policies, return_bounds, confidence)

    def stop_reason(
        self,
        threshold: float,
        *,
        tolerance: float | None = None,
        rule: str = "mean",
        must_beat: float | None = None,
        confidence: float = 0.95,
        num_samples: int = 4096,
        stop_rule: str = "bayes",
        return_bounds: tuple[float, float] | None = None,
    ) -> str | None:
        """Why rolling out may stop now under a deploy rule (`"confident"`,
        `"none_qualifies"`), or `None`.

        `stop_rule="bayes"` (default): :meth:`PolicyPosterior.stop_reason`, the pick within
        `tolerance` of the best with posterior probability `threshold` (None: the default
        tolerance, :meth:`tolerance`), from the selector's own sample stream (so
        :meth:`probability_best` agrees with it).

        `stop_rule="anytime"`: the same claims read from anytime-valid confidence
        sequences on the returns at `threshold` (:meth:`confidence_sequences`, which need
        `return_bounds`), right with probability at least `threshold` whatever the model:
        `"confident"` once the pick's lower end plus the tolerance reaches every other
        candidate's upper end (and, with `must_beat`, its lower end is above the bar);
        `"none_qualifies"` once every upper end is below `must_beat`.
        """
        if stop_rule not in ("bayes", "anytime"):
            raise ArgumentError(f"Expected `stop_rule` in ('bayes', 'anytime'), got {stop_rule!r}.")
        post = self._current_posterior()
        if stop_rule == "anytime":
            if return_bounds is None:
                raise ArgumentError(
                    "Expected `return_bounds` (the least and most an episode can return) with "
                    "stop_rule='anytime', got None."
                )
            bounds, tol = check_bounds(return_bounds), check_tolerance(tolerance)
            if check_threshold(threshold) == 1.0:
                return None  # certainty: no finite number of episodes gives it
            lower, upper = self.confidence_sequences(bounds, float(threshold))
            pick = post.pick(rule, must_beat=must_beat, confidence=confidence)  # type: ignore[arg-type]
            if pick is None:  # the deploy rule's own bar: pick the best by the mean to test
                pick = int(post.mean.argmax())
            return anytime_stop_reason(
                pick,
                lower,
                upper,
                post.default_tolerance() if tol is None else tol,
                must_beat=must_beat,
            )
        return post.stop_reason(
            threshold,
            tolerance=tolerance,
            rule=rule,  # type: ignore[arg-type]
            must_beat=must_beat,
            confidence=confidence,
            samples=self._samples(num_samples),
        )

    def expected_regret(self, num_samples: int = 4096) -> float:
        """Posterior expected simple regret of the current recommendation.

        A caller can stop rolling out once this falls below what a wrong
        choice would cost.
        """
        return self.probability_best_and_regret(num_samples)[1]

    def probability_best_and_regret(self, num_samples: int = 4096) -> tuple[torch.Tensor, float]:
        """:meth:`probability_best` and :meth:`expected_regret` from one set of joint samples.

        The same numbers as the two calls: the joint samples are drawn once per posterior
        (the selector's own stream, seeded by the number of returns) and kept until the
        posterior changes, so asking again (the trace, the stopping rule, the report) is free.

        Examples:
            >>> from torchrl_aops.selection.selector import ActivePolicySelector
            >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])
            >>> sel.observe(1, 2.5)
            >>> p, regret = sel.probability_best_and_regret()
            >>> bool((p == sel.probability_best()).all()), regret == sel.expected_regret()
            (True, True)
        """
        cached = self._draw(num_samples)
        return cached[2].clone(), cached[3]
