"""The selector snapshot of a run (`selector.pt`), beside the log position it reflects.

A snapshot is the selector's `state_dict` (plain tensors, strings and numbers; read back
with `weights_only=True`) and where the log stood when it was written: the number of
returns and the last one's id, the slots reserved and the returns retracted. It is
valid while the log still holds every return it reflects and no return was retracted
since; otherwise the selector is rebuilt from the log. The selector itself is never
imported here: whatever has `state_dict(distances=False)` can be saved.
"""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path
from typing import Any

import torch

from ..files import atomic_torch_save
from .store import SelectionStore


def save_snapshot(path: Path, store: SelectionStore, selector: Any) -> None:
    """Write the selector's state to `path` (the run's snapshot file), with the log position."""
    obs = store.observations
    atomic_torch_save(
        {
            "observations": len(obs),
            "last_observation_id": obs[-1].id if obs else None,
            "reservations": store.num_reserved,  # slots whose suggestion the state reflects
            "retractions": len(store.retractions),  # a later one: rebuilt from the log
            # Without the (K, K) distances, which the store keeps (written once): a snapshot
            # after every return costs O(K), not O(K^2).
            "state_dict": selector.state_dict(distances=False),
        },
        path,
    )


def read_snapshot(path: Path, store: SelectionStore) -> dict[str, Any] | None:
    """The saved snapshot if the log still holds every return it reflects, else `None`."""
    if not path.is_file():
        return None
    try:
        # Plain data only (the selector's state_dict is tensors, strings, numbers and lists).
        snap = torch.load(path, weights_only=True)
    except pickle.UnpicklingError as err:
        # A snapshot of torchrl_aops < 0.2 pickled the GP priors object (or the file is
        # damaged): never unpickled, the selector is rebuilt from the observation log.
        warnings.warn(
            f"Selector snapshot {path} is not plain data ({' '.join(str(err).split())[:120]}); "
            f"rebuilding the selector from the log in {getattr(store, 'path', 'the state')}.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    obs = store.observations
    n = int(snap["observations"])
    in_log = n <= len(obs) and (obs[n - 1].id if n else None) == snap["last_observation_id"]
    # A return retracted since the snapshot: the selector is rebuilt from the log without it.
    same_retractions = int(snap.get("retractions", 0)) == len(store.retractions)
    return snap if in_log and same_retractions else None
