"""What a remote place for a run's background estimates is given, and does with it.

With `--ope-wait` above 0 a run trains the off-policy estimates it has not cached beside its
first episodes (`run/_background.py`): in a local child process, or, with `--backend NAME`,
wherever the plugin registered as `NAME` under :data:`ESTIMATE_BACKEND_GROUP` puts them
(`ray`: :class:`torchrl_aops.integrations.ray.background.RayEstimates`, one Ray task). Such a
plugin is a class `(payload, caches, *, progress, **backend_options)` with `done()`,
`result()` (the cache files it wrote, by name) and `cancel()`; `progress` is called with each
progress state the remote work reports (the dict a progress sink gets; the run writes it to
its `ope_progress.json`, which its bar and `status` read). It is sent the run's pickled
inputs (`payload`: the candidates' ids and policies, the offline data, the estimators'
settings, the run's cache tag) and the run directory's :data:`CACHE_FILES`;
:func:`estimate_payload` does the work in a run directory of its own, and the run writes back
what it returns.

Examples:
    >>> CACHE_FILES
    ('fqe.json', 'model_based.json', 'model_ensemble.pt')
"""

from __future__ import annotations

import pickle
from types import SimpleNamespace

from ..._progress import set_progress_sink
from ..ope_sources import cache_files
from ..rundir import RunDir

__all__ = ["CACHE_FILES", "ESTIMATE_BACKEND_GROUP", "cache_files", "estimate_payload"]

# The caches an estimate writes in a run directory: what a remote task is sent and sends back.
# (`cache_files()` is the registry's at the time of the call: a source registered later too.)
CACHE_FILES = cache_files()
# The entry-point group of the remote places (`select --backend NAME`).
ESTIMATE_BACKEND_GROUP = "torchrl_aops.estimate_backends"


def estimate_payload(payload: bytes, run_dir: str | None = None, *, progress: bool = False) -> None:
    """Estimate a run's pickled inputs, writing the caches of `run_dir` (default: the run's
    own directory, named in the payload); `progress`: report to its progress file.

    The payload is unpickled: it comes from the run that sent it (the policies it loaded,
    the data it read), never from a file.
    """
    from ._offline import ope_estimates
    from ._progress_file import ProgressFile

    ids, policies, data, path, needed, cache_tag = pickle.loads(payload)
    run_dir = path if run_dir is None else run_dir
    if progress:
        set_progress_sink(ProgressFile(RunDir(run_dir).ope_progress_file))
    settings = SimpleNamespace(**needed)  # what `ope_estimates` reads of RunSettings
    ope_estimates(
        ids, policies, data, RunDir(run_dir), settings, progress=False,  # type: ignore[arg-type]
        cache_tag=cache_tag, say=lambda _msg: None, timings={},
    )  # fmt: skip
