"""Anytime-valid confidence sequences on each candidate's mean return, and the stop they give.

The Bayesian stop (:meth:`~torchrl_aops.selection.posterior.PolicyPosterior.stop_reason`)
is as good as the GP: where the model is wrong (FQE that lies, returns that are not
Gaussian) its P(regret <= tolerance) can be too high. The rule here does not rest on
the model. Each candidate's returns, scaled to `[0, 1]` by known `bounds`, get the
predictable plug-in empirical-Bernstein confidence sequence of Waudby-Smith & Ramdas
("Estimating means of bounded random variables by betting", JRSS-B 2024, eq. 13):

    mu_hat_t   = (1/2 + sum_{i<=t} x_i) / (t + 1)
    sigma2_t   = (1/4 + sum_{i<=t} (x_i - mu_hat_i)^2) / (t + 1)
    lambda_t   = min(sqrt(2 log(2/a) / (sigma2_{t-1} t log(1 + t))), 1/2)
    C_t        = sum lambda_i x_i / sum lambda_i
                 +- (log(2/a) + sum 4 (x_i - mu_hat_{i-1})^2 psi(lambda_i)) / sum lambda_i
    psi(l)     = (-log(1 - l) - l) / 4

intersected over time. With `a = (1 - confidence) / K` for each of K candidates, every
candidate's mean lies in its interval at every time at once with probability at least
`confidence` (a union bound), whichever candidates were rolled out and whenever the run
looks. A candidate without returns has the interval `bounds`.

So a stop that reads them is right with probability at least `confidence` whatever the
prior, the kernel or the OPE estimates (the GP still chooses the rollouts): stopping
when the pick's lower end plus the tolerance reaches every other candidate's upper end
stops on a pick within the tolerance of the best, on that event. The price is that
every candidate that could be the best must be measured, the unvisited ones included.

Examples:
    >>> lo, hi = confidence_sequences([(0, 1.0)] * 40 + [(1, 0.0)] * 40, 2, (0.0, 1.0), 0.9)
    >>> bool(lo[0] > hi[1]), [round(float(v), 2) for v in (lo[0], hi[1])]
    (True, [0.81, 0.19])
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence

import torch

from ..errors import ArgumentError
from .posterior import _confidence

__all__ = ["anytime_stop_reason", "check_bounds", "confidence_sequences"]

_LAMBDA_MAX = 0.5  # the truncation `c` of the paper's predictable plug-in


def check_bounds(bounds, name: str = "return_bounds") -> tuple[float, float]:
    """`bounds` as `(low, high)`, finite floats with `low < high`, or a ValueError naming `name`."""
    if (
        isinstance(bounds, (str, bytes))
        or not isinstance(bounds, Sequence)
        or len(bounds) != 2
        or not all(_is_finite(v) for v in bounds)
        or not float(bounds[0]) < float(bounds[1])
    ):
        raise ArgumentError(
            f"Expected `{name}` as two finite numbers low < high (given as (low, high): the "
            f"least and most an episode can return), got {bounds!r}."
        )
    return float(bounds[0]), float(bounds[1])


def _is_finite(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _interval(xs: list[float], log_term: float) -> tuple[float, float]:
    """The running intersection of the PrPl-EB sequence over `xs` (in `[0, 1]`), at the end."""
    lower, upper = 0.0, 1.0
    total = sum_lx = sum_l = sum_v = sq = 0.0
    mu_prev, var_prev = 0.5, 0.25
    for t, x in enumerate(xs, start=1):
        lam = min(math.sqrt(2.0 * log_term / (var_prev * t * math.log1p(t))), _LAMBDA_MAX)
        psi = (-math.log1p(-lam) - lam) / 4.0
        sum_lx += lam * x
        sum_l += lam
        sum_v += 4.0 * (x - mu_prev) ** 2 * psi
        centre, half = sum_lx / sum_l, (log_term + sum_v) / sum_l
        lower, upper = max(lower, centre - half), min(upper, centre + half)
        total += x
        mu_prev = (0.5 + total) / (t + 1)
        sq += (x - mu_prev) ** 2
        var_prev = (0.25 + sq) / (t + 1)
    return lower, max(upper, lower)


def confidence_sequences(
    history: Iterable[tuple[int, float]],
    num_policies: int,
    bounds: tuple[float, float],
    confidence: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(K,)` lower and upper ends of each candidate's anytime-valid interval on its mean return.

    Args:
        history: `(candidate, return)` in the order they were observed.
        num_policies: K; the union bound spends `1 - confidence` over all of them.
        bounds: `(low, high)`: no episode returns less or more (e.g. `(0, 1000)` for a
            dm-control task of 1000 steps, undiscounted).
        confidence: the probability that every mean is inside its interval at all times.

    Raises:
        ValueError: bad `bounds` or `confidence`, or a return outside `bounds` (the
            guarantee would not hold; the message names it).
    """
    low, high = check_bounds(bounds)
    confidence = _confidence(confidence)
    per_arm: list[list[float]] = [[] for _ in range(num_policies)]
    for k, r in history:
        if not low <= r <= high:
            raise ArgumentError(
                f"Expected every return inside `return_bounds` {(low, high)!r}, got {r!r} for "
                f"candidate {k}: the anytime-valid stop's guarantee needs bounds that hold."
            )
        per_arm[k].append((r - low) / (high - low))
    log_term = math.log(2.0 * num_policies / (1.0 - confidence))
    ends = [_interval(xs, log_term) if xs else (0.0, 1.0) for xs in per_arm]
    lo = torch.tensor([e[0] for e in ends], dtype=torch.float64)
    hi = torch.tensor([e[1] for e in ends], dtype=torch.float64)
    return low + (high - low) * lo, low + (high - low) * hi


def anytime_stop_reason(
    pick: int,
    lower: torch.Tensor,
    upper: torch.Tensor,
    tolerance: float,
    *,
    must_beat: float | None = None,
) -> str | None:
    """The stop of the confidence sequences `lower`, `upper`: `"confident"` once the
    pick's lower end plus `tolerance` reaches every other candidate's upper end;
    with `must_beat`, `"none_qualifies"` once every upper end is below the bar (and
    `"confident"` needs the pick's lower end above it too); else `None`.

    Examples:
        >>> lo, hi = torch.tensor([5.0, 0.0]), torch.tensor([6.0, 5.5])
        >>> anytime_stop_reason(0, lo, hi, 0.5), anytime_stop_reason(0, lo, hi, 0.4)
        ('confident', None)
        >>> anytime_stop_reason(0, lo, hi, 0.5, must_beat=7.0)
        'none_qualifies'
    """
    if must_beat is not None:
        if float(upper.max()) < must_beat:
            return "none_qualifies"
        if float(lower[pick]) <= must_beat:
            return None
    others = torch.cat([upper[:pick], upper[pick + 1 :]])
    if others.numel() == 0 or float(lower[pick]) + tolerance >= float(others.max()):
        return "confident"
    return None
