"""The selector of a run, built from its state: the last snapshot, then the log beyond it.

The state (`workflow/state/`) returns the candidates, distances and returns it holds;
this builds the :class:`~torchrl_aops.selection.selector.ActivePolicySelector` from them
(:func:`build_selector`), restores the snapshot when it is still valid and replays what
the log holds after it (:func:`open_selector`, `_replay.py`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ...errors import ArgumentError
from ...selection.config import SelectorConfig
from ...selection.selector import ActivePolicySelector
from ..state._records import ope_sources
from ..state._snapshot import read_snapshot
from ..state.store import SelectionStore
from ._replay import replay, replay_with_suggestions


def _clean_stderr(ope: torch.Tensor, stderr: torch.Tensor) -> torch.Tensor | None:
    stderr = torch.where(torch.isnan(ope), torch.zeros_like(stderr), stderr)
    return None if bool(torch.isnan(stderr).any()) else stderr


def _sources(state: Mapping[str, Any]) -> int:
    """How many OPE sources a selector state holds (`-1`: not a tensor, not comparable)."""
    ope = state.get("ope")
    if not isinstance(ope, torch.Tensor) or ope.dim() not in (1, 2):
        return -1
    return int(ope.shape[0]) if ope.dim() == 2 else 1


def open_selector(
    path: Path, store: SelectionStore, config: SelectorConfig
) -> ActivePolicySelector:
    """The selector of the store's candidates and returns, restored from the last snapshot.

    `config` is the run's :class:`SelectorConfig`, seeded with the run's seed
    (:func:`torchrl_aops.workflow.settings.recorded_selector` of the store's config).

    The snapshot (when valid) restores the selector exactly, including its
    warm-started hyper-parameters and its random stream; candidates added to
    the store after it are added with `add_policy`, only returns recorded
    after it are replayed, and then the suggestions of `select`'s slots
    reserved after it (each with the pending list it was made with), so the
    random stream is where the process that wrote the store left it.
    """
    records = list(store.candidates)
    distances = store.distances
    assert distances is not None  # `RunDir.selector` refuses a state without them
    ids = [r["id"] for r in records]
    try:
        snap = read_snapshot(path, store)
        if snap is not None and not isinstance(snap.get("state_dict"), Mapping):
            raise ArgumentError("no selector state in it")
    except Exception as err:  # a damaged snapshot: the log in the state file is the truth
        warnings.warn(
            f"Selector snapshot {path} is unreadable "
            f"({' '.join(str(err).split())[:200]}); rebuilding the selector from the log in "
            f"{store.path}.",
            RuntimeWarning,
            stacklevel=2,
        )
        snap = None
    k0 = len(records)
    if snap is not None:
        names = list(snap["state_dict"]["names"])
        if names == ids[: len(names)] and _sources(snap["state_dict"]) == len(
            ope_sources(records[: len(names)])
        ):
            k0 = len(names)
        else:  # other candidates, or estimates that arrived after it: rebuilt from the log
            snap = None
    selector = build_selector(records[:k0], distances[:k0, :k0], config)
    start = 0
    if snap is not None:
        sd = snap["state_dict"]
        own = sd.get("distances") is None  # saved without them: the store's
        selector.load_state_dict(sd, distances=distances[:k0, :k0] if own else None)
        start = int(snap["observations"])
    has_ope = selector.observations.num_sources > 0
    has_err = selector.observations.ope_stderr is not None
    sources = ope_sources(records)[: selector.observations.num_sources]
    for j in range(k0, len(records)):
        rec = records[j]
        support = rec.get("ope_support")
        selector.add_policy(
            distances[j, :j],
            ope=[float("nan") if rec.get(v) is None else rec[v] for v, _ in sources]
            if has_ope
            else None,
            ope_stderr=[
                0.0 if rec.get(e) is None or rec.get(v) is None else rec[e] for v, e in sources
            ]
            if has_err
            else None,
            name=ids[j],
            **({"support": float(support)} if support is not None else {}),
        )
    if snap is None:
        replay(store, selector, start=start)
    else:
        after = int(snap.get("reservations", store.num_reserved))
        replay_with_suggestions(selector, store, start=start, after=after)
    return selector


def build_selector(records: Any, distances: Any, config: SelectorConfig) -> ActivePolicySelector:
    """A new selector over the candidate `records` (their OPE sources) and `distances`,
    made by `config` (the run's settings, its seed the run's)."""

    def column(key: str) -> list[float]:
        return [float("nan") if r.get(key) is None else r[key] for r in records]

    sources = ope_sources(records)
    ope = torch.tensor([column(v) for v, _ in sources], dtype=torch.float64)
    stderr = torch.tensor([column(e) for _, e in sources], dtype=torch.float64)
    if len(sources) == 1:  # one source: `(K,)`, as the selector takes it
        ope, stderr = ope[0], stderr[0]
    has_ope = bool(sources)
    support = None
    if "support" in config.ope_trust:
        support = [float(r.get("ope_support") or 0.0) for r in records]
    return ActivePolicySelector(
        distances,
        ope if has_ope else None,
        ope_stderr=_clean_stderr(ope, stderr) if has_ope else None,
        names=[r["id"] for r in records],
        ope_support=support,
        config=config,
    )
