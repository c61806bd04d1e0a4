"""Old module paths (`torchrl_aops.selector`, `torchrl_aops.fqe`, ...) kept for one release.

Version 0.2 moved the modules into the three wings (`selection/`, `offline/`,
`workflow/`) and merged `workflow.dataset` into `workflow.datasets`; it also gathered the
policy zoos into `integrations/zoo/` (`torchrl_aops.integrations.offline_zoo` is now
`torchrl_aops.integrations.zoo.offline`).
`import torchrl_aops.fqe` still works: it returns the module at its new place
(the same object, so patching it patches the real one) and emits a
`DeprecationWarning` naming the new path. The aliases go in 0.3.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings

MOVED: dict[str, str] = {
    "acquisition": "selection.acquisition",
    "checkpoints": "workflow.checkpoints",
    "cli": "workflow.cli",
    "demo": "selection.demo",
    "distances": "selection.distances",
    "fingerprint": "offline.fingerprint",
    "fqe": "offline.fqe",
    "gp": "selection.models.gp",
    "hook": "workflow.hook",
    "independent": "selection.models.independent",
    "kernels": "selection.models.kernels",
    "noise": "selection.models.noise",
    "observations": "selection.observations",
    "pipeline": "workflow.pipeline",
    "posterior": "selection.posterior",
    "priors": "selection.models.priors",
    "report": "workflow.report",
    "rollouts": "workflow.rollouts",
    "selector": "selection.selector",
    "store": "workflow.state.store",
    "synthetic": "selection.synthetic",
    "workflow.dataset": "workflow.datasets",  # merged in 0.2: one dataset module
    # 0.2 gathered the zoos and their training into one subpackage, integrations/zoo/ (the
    # adapters envs, mcap/, ray/ stay where they are). Names only: nothing is imported here.
    "integrations.offline_zoo": "integrations.zoo.offline",
    "integrations._zoo_training": "integrations.zoo._training",
    "integrations._offline_training": "integrations.zoo._offline_training",
}
_PACKAGE = __name__.rpartition(".")[0]


def _old_name(fullname: str) -> str | None:
    """`"torchrl_aops.workflow.dataset"` -> `"workflow.dataset"` (`None` outside the package)."""
    prefix = f"{_PACKAGE}."
    return fullname[len(prefix) :] if fullname.startswith(prefix) else None


class _MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves `torchrl_aops.<old>` to the module at its new path."""

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec] = {}

    def find_spec(self, fullname, path=None, target=None):
        if _old_name(fullname) not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = f"{_PACKAGE}.{MOVED[_old_name(spec.name)]}"
        # The adapters' names are not re-exported by the package itself.
        where = f"`{new}`" if ".integrations." in new else f"`{_PACKAGE}` or `{new}`"
        warnings.warn(
            f"`{spec.name}` moved to `{new}` in torchrl_aops 0.2; the old path goes in 0.3 "
            f"(import the names from {where}).",
            DeprecationWarning,
            stacklevel=2,
        )
        module = importlib.import_module(new)
        sys.modules[spec.name] = module
        self._specs[spec.name] = module.__spec__  # the import system overwrites it
        return module

    def exec_module(self, module):
        # Already executed at its new path; give it back its own spec.
        module.__spec__ = self._specs.pop(module.__spec__.name, module.__spec__)


def install() -> None:
    """Add the finder once (idempotent)."""
    if not any(isinstance(f, _MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(_MovedModuleFinder())
