"""The pieces of a run's offline step: each OPE source's estimates, and the trust feature.

Each source is computed through its cache in the run directory (`_cache.py`), so a rerun
or a resumed run reads it back; these functions only gather what the step needs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .._cache import support_feature
from ..ope_sources import sources_of
from ..rundir import RunDir
from ..settings import RunSettings


def ope_estimates(
    ids: Sequence[str],
    policies: Sequence[torch.nn.Module],
    data: Any,
    run_dir: RunDir,
    s: RunSettings,
    *,
    progress: bool,
    cache_tag: str,
    say: Callable[[str], None],
    timings: dict[str, float],
    cached_only: bool = False,
) -> tuple[dict[str, torch.Tensor], dict[str, list[Any]]] | None:
    """Each OPE source's values and errors, `(K,)` each, by the candidate record's key.

    With `cached_only`, nothing is estimated: `None` unless every source's cache
    holds every candidate.

    Returns:
        The estimates (`ope`, `ope_stderr`, `ope_model`, ...) and their diagnostics
        (FQE's TD error, divergence and steps, the model's disagreement), by record key
        (`fqe_td_error`, ...). The seconds each source took go to `timings`.
    """
    common = dict(
        gamma=s.gamma, seed=s.seed, progress=progress, data_id=cache_tag, cached_only=cached_only
    )
    out: dict[str, torch.Tensor] = {}
    computed, spent = [], {}
    for source in sources_of(s.ope):
        t = time.perf_counter()
        if not cached_only:
            say(f"{source.says} of {len(ids)} candidates")
        settings = {source.settings_kwarg: source.settings_of(s)}
        est = source.estimator()(ids, policies, data, run_dir, **settings, **common)
        if est is None:
            return None
        computed.append((source, est))
        spent[f"{source.name}_s"] = time.perf_counter() - t
    timings.update(spent)
    diagnostics: dict[str, list[Any]] = {}
    for source, est in computed:
        out[source.value_key], out[source.stderr_key] = est.value, est.stderr
        for diag, values in est.diagnostics.items():
            diagnostics[f"{source.name}_{diag}"] = values
    return out, diagnostics


def support_values(
    s: RunSettings,
    estimates: dict[str, torch.Tensor],
    diagnostics: dict[str, list[Any]],
    *,
    data: Any,
    fingerprint: Any,
    actions: Any,
) -> torch.Tensor | None:
    """The trust feature of a support kind of `ope_trust`, one per candidate (`None`: none)."""
    if s.uses_support and s.trust_feature == "disagreement":
        disagreement = diagnostics["model_disagreement"]
        return _finite_or_max(
            torch.tensor([math.nan if v is None else v for v in disagreement], dtype=torch.float64)
        )
    if s.uses_support:
        first = estimates[sources_of(s.ope)[0].value_key]
        return support_feature(
            s.trust_feature,
            ope=first,
            data=data,
            gamma=s.gamma,
            fingerprint=fingerprint,
            actions=actions,
        )
    return None


def optional(x: torch.Tensor) -> float | None:
    """A record's number: `None` for nan (no estimate)."""
    return None if torch.isnan(x) else float(x)


def _finite_or_max(x: torch.Tensor) -> torch.Tensor:
    """`x` with its nans (diverged rollouts) set to its largest finite value (or 0)."""
    finite = torch.isfinite(x)
    top = x[finite].max() if finite.any() else torch.zeros((), dtype=x.dtype)
    return torch.where(finite, x, top)
