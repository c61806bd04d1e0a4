"""Selector persistence of a selection run: snapshots next to the observation log."""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..errors import ArgumentError
from ..selection.selector import ActivePolicySelector
from .files import atomic_torch_save
from .store import SelectionStore


def _clean_stderr(ope: torch.Tensor, stderr: torch.Tensor) -> torch.Tensor | None:
    stderr = torch.where(torch.isnan(ope), torch.zeros_like(stderr), stderr)
    return None if bool(torch.isnan(stderr).any()) else stderr


def save_snapshot(path: Path, store: SelectionStore, selector: ActivePolicySelector) -> None:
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


def _read_snapshot(path: Path, store: SelectionStore) -> dict[str, Any] | None:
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


def open_selector(
    path: Path, store: SelectionStore, selector_kwargs: Mapping[str, Any], seed: int
) -> ActivePolicySelector:
    """The selector of the store's candidates and returns, restored from the last snapshot.

    The snapshot (when valid) restores the selector exactly, including its
    warm-started hyper-parameters and its random stream; candidates added to
    the store after it are added with `add_policy`, only returns recorded
    after it are replayed, and then the suggestions of `select`'s slots
    reserved after it (each with the pending list it was made with), so the
    random stream is where the process that wrote the store left it.
    """
    records = list(store.candidates)
    distances = store.distances
    ids = [r["id"] for r in records]
    try:
        snap = _read_snapshot(path, store)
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
        if names == ids[: len(names)]:
            k0 = len(names)
        else:
            snap = None
    selector = build_selector(records[:k0], distances[:k0, :k0], selector_kwargs, seed)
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
        store.replay(selector, start=start)
    else:
        after = int(snap.get("reservations", store.num_reserved))
        _replay(selector, store, start=start, after=after)
    return selector


def _replay(
    selector: ActivePolicySelector, store: SelectionStore, *, start: int, after: int
) -> None:
    """Replay the returns from `start` on and `select`'s later suggestions, in their order.

    The suggestions are those of `select`'s slots numbered `after` or more. A
    suggestion moves the random stream on and may refit the model; made again
    at the point it was made (after the returns logged before it), it leaves
    the selector where the process that wrote the store left it.
    """
    observations = store.observations
    done = start
    for r in store.reservations:
        info = r.get("info") or {}
        if r["seed"] < after or info.get("source") != "select" or "pending" not in info:
            continue
        until = min(int(info.get("observed", done)), len(observations))
        if until > done:
            store.replay(selector, start=done, stop=until)
        done = max(done, until)
        selector.suggest(pending=[int(k) for k in info["pending"]])
    store.replay(selector, start=done)


# The OPE sources a candidate record may hold, in the selector's order: the source's name (as
# `--ope` spells it), its value and stderr keys, and the diagnostics the report shows, recorded
# as `<name>_<diagnostic>` (`fqe_td_error`, ...; the values caches in `_cache.py` keep them).
OPE_SOURCES = (
    ("fqe", "ope", "ope_stderr", ("td_error", "diverged", "stopped_early", "steps")),
    ("model", "ope_model", "ope_model_stderr", ("disagreement", "diverged")),
)
# (value key, stderr key) of each source.
OPE_RECORD_KEYS = tuple((v, e) for _, v, e, _ in OPE_SOURCES)


def ope_sources(records) -> list[tuple[str, str]]:
    """The OPE sources that the candidate records hold (any candidate with a value)."""
    return [(v, e) for v, e in OPE_RECORD_KEYS if any(r.get(v) is not None for r in records)]


def build_selector(records, distances, selector_kwargs, seed) -> ActivePolicySelector:
    def column(key: str) -> list[float]:
        return [float("nan") if r.get(key) is None else r[key] for r in records]

    sources = ope_sources(records)
    ope = torch.tensor([column(v) for v, _ in sources], dtype=torch.float64)
    stderr = torch.tensor([column(e) for _, e in sources], dtype=torch.float64)
    if len(sources) == 1:  # one source: `(K,)`, as the selector takes it
        ope, stderr = ope[0], stderr[0]
    has_ope = bool(sources)
    kwargs = dict(selector_kwargs)
    if "support" in str(kwargs.get("ope_trust", "shared")):
        kwargs["ope_support"] = [float(r.get("ope_support") or 0.0) for r in records]
    return ActivePolicySelector(
        distances,
        ope if has_ope else None,
        ope_stderr=_clean_stderr(ope, stderr) if has_ope else None,
        names=[r["id"] for r in records],
        seed=seed,
        **kwargs,
    )
