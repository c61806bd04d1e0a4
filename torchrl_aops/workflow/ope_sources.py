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

Adding a source is one new file and one entry here: the file holds its run's cached
estimate (as `_cache.compute_fqe` does FQE's) and the hook's estimate of one snapshot (as
`_hook_estimates.SnapshotEstimates._fqe`), and the entry names them (`"module:function"`),
its record keys, diagnostics and cache files. Its settings (`settings=None`) are then
`RunSettings.ope_options[name]`, which `select --ope-option NAME.KEY=VALUE`,
`select_checkpoints(ope_options=)` and the hook's `ope_options=` give; FQE and the model keep
fields of their own (`RunSettings.fqe`, `.model`), as they had before the registry.
`tests/workflow/test_ope_sources.py` adds a source this way and runs it end to end.

Examples:
    >>> [s.name for s in SOURCES.values()]
    ['fqe', 'model']
    >>> SOURCES["model"].value_key, SOURCES["model"].settings
    ('ope_model', 'model')
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["SOURCES", "OPESource", "cache_files", "ope_record_keys", "sources_of"]


@dataclass(frozen=True)
class OPESource:
    """One off-policy estimate of the candidates' values.

    Attributes:
        name: its name in `--ope`, the report and the influence shares (`"fqe"`).
        value_key, stderr_key: the candidate record's keys of its value and error.
        diagnostics: what the report shows of it, recorded as `<name>_<diagnostic>`.
        settings: the :class:`~torchrl_aops.workflow.settings.RunSettings` field of its
            settings (a mapping of the estimator's keyword arguments); `None`: its entry of
            `RunSettings.ope_options`.
        estimate: `"module:function"` of the run's cached estimate, called as
            `f(ids, policies, data, run_dir, gamma=, seed=, progress=, data_id=,
            cached_only=, **{settings_kwarg: settings})` and returning
            :class:`~torchrl_aops.workflow._cache.OPEValues` (`None`: not all cached).
        settings_kwarg: the keyword of `estimate` that takes the settings.
        hook: `"module:function"` (or `"module:Class.method"`) of the Trainer hook's
            estimate of one snapshot, called as `f(estimates, policy)` with the hook
            (:class:`~torchrl_aops.workflow._hook_estimates.SnapshotEstimates`: its
            `_settings`, `replay_buffer`, `gamma`, `seed`) and returning
            `(value, stderr, {diagnostic: value})`.
        says: what a run says while it computes it (`"FQE"`).
        cache_files: the files its estimate writes in the run directory (what a remote
            place for the estimates is sent and sends back).
    """

    name: str
    value_key: str
    stderr_key: str
    diagnostics: tuple[str, ...]
    settings: str | None
    estimate: str
    settings_kwarg: str
    hook: str
    says: str
    cache_files: tuple[str, ...] = ()

    def estimator(self) -> Callable[..., Any]:
        """The `estimate` function, imported."""
        return _resolve(self.estimate)

    def hook_estimate(self) -> Callable[..., Any]:
        """The hook's `f(estimates, policy)`, imported."""
        return _resolve(self.hook)

    def settings_of(self, run: Any) -> Mapping[str, Any]:
        """Its settings in the run's `RunSettings` (its field, or its `ope_options` entry)."""
        if self.settings is None:
            return dict(run.ope_options.get(self.name, {}))
        return getattr(run, self.settings)


def _resolve(path: str) -> Callable[..., Any]:
    """`"module:name.attr"` imported."""
    module, _, names = path.partition(":")
    found: Any = importlib.import_module(module)
    for name in names.split("."):
        found = getattr(found, name)
    return found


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
            hook="torchrl_aops.workflow._hook_estimates:SnapshotEstimates._fqe",
            says="FQE",
            cache_files=("fqe.json",),
        ),
        OPESource(
            name="model",
            value_key="ope_model",
            stderr_key="ope_model_stderr",
            diagnostics=("disagreement", "diverged"),
            settings="model",
            estimate="torchrl_aops.workflow._cache:compute_model_based",
            settings_kwarg="model_kwargs",
            hook="torchrl_aops.workflow._hook_estimates:SnapshotEstimates._model",
            says="model-based OPE",
            cache_files=("model_based.json", "model_ensemble.pt"),
        ),
    )
}


def sources_of(names: Sequence[str]) -> list[OPESource]:
    """The sources named in `names` (a run's `ope`), in the selector's order."""
    return [s for s in SOURCES.values() if s.name in names]


def ope_record_keys() -> tuple[tuple[str, str], ...]:
    """`(value key, stderr key)` of every source, in the selector's order."""
    return tuple((s.value_key, s.stderr_key) for s in SOURCES.values())


def cache_files() -> tuple[str, ...]:
    """The files every source's estimate writes in a run directory, in the registry's order."""
    return tuple(f for s in SOURCES.values() for f in s.cache_files)
