"""The off-policy estimates a run can use, each declared once: one :class:`OPESource` entry.

The run's offline step (`run/_offline.py`), the store's candidate records
(`state/_records.py`), the report, the settings' `ope` names and the Trainer hook read
what a source is from here: its name (as `--ope` spells it), the candidate record's keys
for its value and standard error, the diagnostics the report shows (recorded as
`<name>_<diagnostic>`), the :class:`~torchrl_aops.workflow.settings.RunSettings` field
that holds its settings, the cached estimate of a run's candidates and the hook's
estimate of one snapshot. The order of :data:`SOURCES` is the selector's order of
the sources (`settings.OPE_SOURCES` is their names). Importing this module imports no
torch: the functions are named, and imported when a run asks for them.

Adding a source: its estimator (a module of the `offline` wing), a cached `estimate`
function beside `_cache.compute_fqe`, a hook method beside
`_hook_estimates.SnapshotEstimates._fqe`, a `RunSettings` field for its settings, and one
entry here.

Examples:
    >>> [s.name for s in SOURCES.values()]
    ['fqe', 'model']
    >>> SOURCES["model"].value_key, SOURCES["model"].settings
    ('ope_model', 'model')
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["SOURCES", "OPESource", "ope_record_keys", "sources_of"]


@dataclass(frozen=True)
class OPESource:
    """One off-policy estimate of the candidates' values.

    Attributes:
        name: its name in `--ope`, the report and the influence shares (`"fqe"`).
        value_key, stderr_key: the candidate record's keys of its value and error.
        diagnostics: what the report shows of it, recorded as `<name>_<diagnostic>`.
        settings: the :class:`~torchrl_aops.workflow.settings.RunSettings` field of its
            settings (a mapping of the estimator's keyword arguments).
        estimate: `"module:function"` of the run's cached estimate, called as
            `f(ids, policies, data, run_dir, gamma=, seed=, progress=, data_id=,
            cached_only=, **{settings_kwarg: settings})` and returning
            :class:`~torchrl_aops.workflow._cache.OPEValues` (`None`: not all cached).
        settings_kwarg: the keyword of `estimate` that takes the settings.
        hook_method: the :class:`~torchrl_aops.workflow._hook_estimates.SnapshotEstimates`
            method estimating one snapshot: `(value, stderr, {diagnostic: value})`.
        says: what a run says while it computes it (`"FQE"`).
    """

    name: str
    value_key: str
    stderr_key: str
    diagnostics: tuple[str, ...]
    settings: str
    estimate: str
    settings_kwarg: str
    hook_method: str
    says: str

    def estimator(self) -> Callable[..., Any]:
        """The `estimate` function, imported."""
        module, _, function = self.estimate.partition(":")
        return getattr(importlib.import_module(module), function)


SOURCES: dict[str, OPESource] = {
    s.name: s
    for s in (
        OPESource(
            name="fqe",
            value_key="ope",
            stderr_key="ope_stderr",
            diagnostics=("td_error", "diverged", "stopped_early", "steps"),
            settings="fqe",
            estimate="torchrl_aops.workflow._cache:compute_fqe",
            settings_kwarg="fqe_kwargs",
            hook_method="_fqe",
            says="FQE",
        ),
        OPESource(
            name="model",
            value_key="ope_model",
            stderr_key="ope_model_stderr",
            diagnostics=("disagreement", "diverged"),
            settings="model",
            estimate="torchrl_aops.workflow._cache:compute_model_based",
            settings_kwarg="model_kwargs",
            hook_method="_model",
            says="model-based OPE",
        ),
    )
}


def sources_of(names: Sequence[str]) -> list[OPESource]:
    """The sources named in `names` (a run's `ope`), in the selector's order."""
    return [s for s in SOURCES.values() if s.name in names]


def ope_record_keys() -> tuple[tuple[str, str], ...]:
    """`(value key, stderr key)` of every source, in the selector's order."""
    return tuple((s.value_key, s.stderr_key) for s in SOURCES.values())
