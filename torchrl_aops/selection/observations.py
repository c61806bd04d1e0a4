"""What has been observed about each policy: OPE estimates and episodic returns.

Returns are kept as per-policy sufficient statistics (count, mean, and the sum
of squared deviations from the mean, updated with Welford's recurrence), so the
models cost O(K^3) however many rollouts were made. The observation log itself
lives in the selector (it is what `state_dict` saves).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# The rule for a return has its own module (it imports no torch); its 0.2 home is here too.
from .returns import MAX_ABS_RETURN as MAX_ABS_RETURN
from .returns import check_return as check_return

__all__ = ["MAX_ABS_RETURN", "PolicyObservations", "check_return"]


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
