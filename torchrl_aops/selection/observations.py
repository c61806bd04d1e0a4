"""What has been observed about each policy: OPE estimates and episodic returns.

Returns are kept as per-policy sufficient statistics (count, mean, and the sum
of squared deviations from the mean, updated with Welford's recurrence), so the
models cost O(K^3) however many rollouts were made. The observation log itself
lives in the selector (it is what `state_dict` saves).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import torch

from ..errors import ArgumentError, ArgumentTypeError

__all__ = ["MAX_ABS_RETURN", "PolicyObservations", "check_return"]

# Returns and OPE values are squared inside the models (scatter, standardisation): beyond this
# magnitude float64 overflows, so larger values are refused instead of poisoning the posterior.
MAX_ABS_RETURN = 1e100


def check_return(value: Any, *, name: str = "value", of: str | None = None) -> float:
    """An episodic return as a float, or the error every door gives for it.

    The one rule for returns, applied wherever one enters a run (the selector,
    the state store, the operator's `observe`, the run loop, the Trainer hook):
    a real number (a one-element tensor or array is fine), finite, of magnitude
    at most :data:`MAX_ABS_RETURN`. A value that passes here is never refused
    later, when the log is replayed into a selector.

    Args:
        value: the return.

    Keyword Args:
        name: what the caller calls it in its message (`value`, `RETURN`).
        of: whose return it is, for the message (e.g. `"policy 3"`).

    Returns:
        The return as a Python float.

    Raises:
        TypeError: not a number.
        ValueError: nan, infinite, beyond `1e100` in magnitude, or several values.

    Examples:
        >>> check_return(-141.7)
        -141.7
        >>> check_return(1e308, of="policy 2")
        Traceback (most recent call last):
        ...
        torchrl_aops.errors.ArgumentError: Expected `value` with magnitude at most 1e+100, got \
1e+308 for policy 2: values this large cannot be represented once squared; rescale the reward.
    """
    where = f" for {of}" if of else ""
    if isinstance(value, torch.Tensor) or (hasattr(value, "size") and hasattr(value, "item")):
        size = value.numel() if isinstance(value, torch.Tensor) else value.size
        if size != 1:
            shape = tuple(getattr(value, "shape", ()))
            raise ArgumentError(
                f"Expected one return for `{name}`{where}, got {size} (shape {shape})."
            )
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(
            f"Expected `{name}` to be a real number{where}, got {type(value).__name__}."
        )
    out = float(value)
    if not math.isfinite(out):
        raise ArgumentError(
            f"Expected `{name}` to be finite, got {out}{where}; "
            "drop the episode or fix the environment's reward."
        )
    if abs(out) > MAX_ABS_RETURN:
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_RETURN:g}, got {out:g}{where}: "
            "values this large cannot be represented once squared; rescale the reward."
        )
    return out


@dataclass
class PolicyObservations:
    """OPE values and return statistics of K policies, in float64.

    Attributes:
        ope: `(M, K)` OPE estimates from M sources; nan where a source has no
            estimate for a policy. `M` may be 0.
        ope_stderr: `(M, K)` known standard errors of those estimates, or None.
        count: `(K,)` number of returns observed per policy.
        mean: `(K,)` mean observed return (0 where `count == 0`).
        m2: `(K,)` sum of squared deviations of the returns from their mean.
    """

    ope: torch.Tensor
    ope_stderr: torch.Tensor | None
    count: torch.Tensor
    mean: torch.Tensor
    m2: torch.Tensor

    @classmethod
    def empty(cls, num_policies: int, ope: torch.Tensor | None = None, ope_stderr=None):
        z = torch.zeros(num_policies, dtype=torch.float64)
        if ope is None:
            ope = torch.zeros(0, num_policies, dtype=torch.float64)
        return cls(ope=ope, ope_stderr=ope_stderr, count=z.clone(), mean=z.clone(), m2=z.clone())

    @property
    def num_policies(self) -> int:
        return self.count.shape[0]

    @property
    def num_sources(self) -> int:
        return self.ope.shape[0]

    @property
    def num_returns(self) -> int:
        return int(self.count.sum())

    def add_return(self, k: int, value: float) -> None:
        """Welford update of policy `k` with one return."""
        n = self.count[k] + 1.0
        delta = value - self.mean[k]
        self.mean[k] += delta / n
        self.m2[k] += delta * (value - self.mean[k])
        self.count[k] = n

    def clone(self) -> PolicyObservations:
        return PolicyObservations(
            ope=self.ope.clone(),
            ope_stderr=None if self.ope_stderr is None else self.ope_stderr.clone(),
            count=self.count.clone(),
            mean=self.mean.clone(),
            m2=self.m2.clone(),
        )

    def extend(self, ope_column: torch.Tensor, stderr_column: torch.Tensor | None) -> None:
        """Append one policy with OPE values `(M,)` (nan for none) and no returns."""
        self.ope = torch.cat([self.ope, ope_column.reshape(-1, 1).to(self.ope)], dim=1)
        if self.ope_stderr is not None:
            col = (
                stderr_column
                if stderr_column is not None
                else torch.full_like(ope_column, float("nan"))
            )
            self.ope_stderr = torch.cat(
                [self.ope_stderr, col.reshape(-1, 1).to(self.ope_stderr)], 1
            )
        z = torch.zeros(1, dtype=torch.float64)
        self.count = torch.cat([self.count, z])
        self.mean = torch.cat([self.mean, z])
        self.m2 = torch.cat([self.m2, z])

    def location_scale(self) -> tuple[float, float]:
        """A centre and scale of the observed values, used to standardise them.

        The centre is the mean of all OPE values and per-policy mean returns; the
        scale their standard deviation, else the pooled within-policy standard
        deviation of the returns, else 1.
        """
        vals = [self.ope[~torch.isnan(self.ope)]]
        seen = self.count > 0
        vals.append(self.mean[seen])
        v = torch.cat(vals)
        if v.numel() == 0:
            return 0.0, 1.0
        centre = float(v.mean())
        scale = float(v.std()) if v.numel() > 1 else 0.0
        if not scale > 1e-12:
            dof = float((self.count - 1).clamp_min(0).sum())
            scale = (float(self.m2.sum()) / dof) ** 0.5 if dof > 0 else 0.0
        if not scale > 1e-12:
            scale = max(abs(centre), 1.0)
        return centre, scale
