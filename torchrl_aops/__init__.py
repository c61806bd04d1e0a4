"""torchrl_aops: Active Offline Policy Selection (A-OPS) for TorchRL."""

from __future__ import annotations

from .distances import action_distances as action_distances

__all__ = sorted(["action_distances"])

__version__ = "0.1.0"
