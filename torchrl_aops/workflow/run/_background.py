"""A run's off-policy estimates trained beside its episodes (`RunOptions.ope_wait > 0`).

:class:`BackgroundEstimates` runs :func:`~torchrl_aops.workflow.run._offline.ope_estimates`
in a child Python process (`python -m torchrl_aops.workflow.run._background`: a fresh
interpreter that imports neither the parent's `__main__` nor its threads), which reads the
inputs pickled on its standard input and writes the run directory's caches exactly as the
foreground would. The parent reads the estimates back from those caches (JSON), so a run
killed while they train finds what had finished and trains the rest again. The child ends
itself when its parent dies (Linux: `PR_SET_PDEATHSIG`).

What cannot travel to a child (a policy class defined in an interactive session, data that
does not pickle) is estimated in a thread of this process instead. A child that fails
(it cannot unpickle a policy whose class lives in the parent's `__main__`, or the
estimator raises) is not retried in the background: :meth:`BackgroundEstimates.result`
estimates in the foreground, with a warning naming the reason, so a real error of the
estimator is raised there as it would be without `ope_wait`.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from ..files import atomic_write_bytes
from ..rundir import RunDir
from ..settings import RunOptions, RunSettings
from ._offline import ope_estimates
from ._progress_file import ProgressFile, read_progress
from .remote import ESTIMATE_BACKEND_GROUP, cache_files, estimate_payload

__all__ = ["BackgroundEstimates", "arrival_note", "offline_estimates", "read_progress"]

Estimates = tuple[dict[str, torch.Tensor], dict[str, list[Any]]]
# The fields of RunSettings the estimators read (`ope_estimates`): all a child is sent.
_ESTIMATOR_SETTINGS = ("gamma", "seed", "ope", "fqe", "model", "ope_options")


def _die_with_parent(parent: int) -> None:
    """End this process when `parent` dies (Linux; elsewhere a no-op), or now if it has."""
    if sys.platform == "linux":
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # it died before the request: nobody waits for this work
        os._exit(0)


def _quiet(_msg: str) -> None:
    pass


def _work(args: tuple, say: Callable[[str], None], timings: dict[str, float]) -> Estimates:
    """The estimates of `args` (`ids, policies, data, run_dir, settings, cache_tag`)."""
    ids, policies, data, run_dir, settings, cache_tag = args
    out = ope_estimates(
        ids, policies, data, RunDir(run_dir), settings, progress=False, cache_tag=cache_tag,
        say=say, timings=timings,
    )  # fmt: skip
    assert out is not None  # not cached_only: every source is estimated
    return out


def _child_main() -> None:
    """The child: its parent's pid in argv, the pickled inputs on stdin, the caches written."""
    _die_with_parent(int(sys.argv[1]))
    torch.set_num_threads(max(1, int(sys.argv[2])))
    estimate_payload(sys.stdin.buffer.read(), progress=True)


def _unimportable(policies: Sequence[torch.nn.Module]) -> str | None:
    """The first class among the policies' modules that a fresh interpreter could not import
    by its module's name (defined in `__main__`, in a `file.py` factory, in a function), or
    `None`."""
    import importlib.util

    for policy in policies:
        for module in policy.modules():
            cls = type(module)
            name = cls.__module__
            if name == "__main__" or "<locals>" in cls.__qualname__:
                return f"{name}.{cls.__qualname__}"
            try:
                found = importlib.util.find_spec(name) is not None
            except (ImportError, ValueError):  # a module made from a file, not on the path
                found = False
            if not found or name.startswith("_torchrl_aops_factory_"):
                return f"{name}.{cls.__qualname__}"
    return None


def _remote_backend(name: str) -> Any:
    """The class registered for `name` under :data:`ESTIMATE_BACKEND_GROUP`, or `None`."""
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=ESTIMATE_BACKEND_GROUP) if ep.name == name]
    return found[0].load() if found else None


def offline_estimates(
    ids: Sequence[str],
    policies: Sequence[torch.nn.Module],
    data: Any,
    run_dir: RunDir,
    settings: RunSettings,
    options: RunOptions,
    *,
    cache_tag: str,
    say: Callable[[str], None],
    timings: dict[str, float],
    hold: bool,
) -> tuple[Estimates | None, BackgroundEstimates | None]:
    """The run's estimates now, or `(None, the background that holds or trains them)`.

    Not now when `options.ope_wait` lets at least one episode start before them, the
    settings estimate something and a support kind of `ope_trust` does not need them
    before the selector exists: the caches' estimates are then held back while `hold`
    (the run has not reached `ope_wait`'s share yet, so they join where they would have
    joined had they been trained now), and the others train in the background.
    """
    s = settings
    kw: dict[str, Any] = dict(
        progress=options.progress, cache_tag=cache_tag, say=say, timings=timings
    )
    if s.ope and options.episodes_before_ope > 0 and not s.uses_support:
        found = ope_estimates(ids, policies, data, run_dir, s, cached_only=True, **kw)
        args = (list(ids), list(policies), data, run_dir, s, cache_tag)
        if found is not None:
            return (None, BackgroundEstimates.ready(found, args, say)) if hold else (found, None)
        say(
            f"off-policy estimates ({', '.join(s.ope)}) of {len(ids)} candidates: training in "
            f"the background; the first {options.episodes_before_ope} episode(s) run without them"
        )
        remote = None if options.backend != "ray" else ("ray", options.backend_options or {})
        bg = BackgroundEstimates(
            ids, policies, data, run_dir, s, cache_tag=cache_tag, say=say, remote=remote
        )
        return None, bg
    return ope_estimates(ids, policies, data, run_dir, s, **kw), None


def arrival_note(
    settings: RunSettings, options: RunOptions, arrival: Any, joined: bool
) -> dict[str, Any]:
    """The report's note of when the background estimates joined the run: `arrival` (the
    store's), or `None` when a run that could have waited for them ended without them
    (`joined`: the candidates hold estimates); nothing for a run that waited for them."""
    if arrival is not None:
        return {"ope_wait": options.ope_wait, "ope_arrival": arrival}
    if settings.ope and not joined and options.episodes_before_ope > 0:
        return {"ope_wait": options.ope_wait, "ope_arrival": None}
    return {}


class BackgroundEstimates:
    """The OPE estimates of `ids` training in the background; ask :meth:`done`, then :meth:`result`.

    Args:
        ids, policies, data, run_dir, settings, cache_tag: as
            :func:`~torchrl_aops.workflow.run._offline.ope_estimates` takes them.
        say: where the notes go.
        process: train in a child process (default); `False`: in a thread of this one.

    Attributes:
        where: `"process"`, `"thread"`, or `"foreground"` after a child that failed.
        started: when the background work started (`time.perf_counter()`).
    """

    def __init__(
        self,
        ids: Sequence[str],
        policies: Sequence[torch.nn.Module],
        data: Any,
        run_dir: RunDir,
        settings: RunSettings,
        *,
        cache_tag: str,
        say: Callable[[str], None],
        process: bool = True,
        remote: tuple[str, Mapping[str, Any]] | None = None,
    ) -> None:
        self._args = (list(ids), list(policies), data, run_dir, settings, cache_tag)
        self._say = say
        self.started = time.perf_counter()
        self.wall_started = time.time()
        self.waited_from: float | None = None
        self._proc: subprocess.Popen | None = None
        self._thread: cf.ThreadPoolExecutor | None = None
        self._future: cf.Future | None = None
        self._remote: Any = None
        payload = self._payload(data) if process else None
        if payload is not None and remote is not None and self._start_remote(payload, *remote):
            return
        if payload is None:
            self.where = "thread"
            self._thread = cf.ThreadPoolExecutor(1, thread_name_prefix="aops-ope")
            self._future = self._thread.submit(_work, self._args, _quiet, {})
            return
        self.where = "process"
        self._stderr = tempfile.TemporaryFile()
        # The child imports what this process can: its module search path goes along.
        path = os.pathsep.join(p for p in [*sys.path, os.environ.get("PYTHONPATH", "")] if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(os.getpid()), str(torch.get_num_threads())],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=self._stderr,
            env={**os.environ, "PYTHONPATH": path},
        )
        self._writer = cf.ThreadPoolExecutor(1, thread_name_prefix="aops-ope-feed")
        self._fed = self._writer.submit(self._feed, self._proc, payload)

    def _start_remote(self, payload: bytes, name: str, options: Mapping[str, Any]) -> bool:
        """The estimates as a task of the `name` backend (`--backend ray`), the run
        directory's caches sent with them; `False` (a note said) where none is registered."""
        backend = _remote_backend(name)
        if backend is None:
            self._say(f"no remote place for the estimates with --backend {name}: a local child")
            return False
        path = self._args[3].path
        caches = {n: (path / n).read_bytes() for n in cache_files() if (path / n).is_file()}
        progress = ProgressFile(self._args[3].ope_progress_file)  # the task's, relayed here
        self._remote = backend(payload, caches, progress=progress, **dict(options))
        self.where = name
        return True

    @classmethod
    def ready(
        cls, found: Estimates, args: tuple, say: Callable[[str], None]
    ) -> BackgroundEstimates:
        """Estimates already in hand (the caches held them), joining by the same rule."""
        self = cls.__new__(cls)
        self._args, self._say = args, say
        self.started, self.waited_from, self.where = time.perf_counter(), None, "cache"
        self.wall_started = time.time()
        self._proc, self._thread, self._remote = None, None, None
        self._future = cf.Future()
        self._future.set_result(found)
        return self

    @property
    def _pool_open(self) -> bool:
        return self._proc is not None or self._future is not None or self._remote is not None

    @staticmethod
    def _feed(proc: subprocess.Popen, payload: bytes) -> None:
        try:
            assert proc.stdin is not None
            proc.stdin.write(payload)
            proc.stdin.close()
        except (BrokenPipeError, OSError):  # the child died first: its exit code says why
            pass

    def _payload(self, data: Any) -> bytes | None:
        """The pickled inputs for a child, or `None` (with a note) when they do not pickle."""
        from tensordict import TensorDictBase

        ids, policies, _, run_dir, settings, cache_tag = self._args
        if not isinstance(data, TensorDictBase):  # a replay buffer: its transitions travel
            data = data[:]
        # What the estimators read of the settings: the env (a factory the child may not be
        # able to import, and does not need) stays here.
        needed = {name: getattr(settings, name) for name in _ESTIMATOR_SETTINGS}
        local = _unimportable(policies)
        try:
            if local is not None:  # a class a fresh interpreter cannot import
                raise TypeError(f"the class {local} lives in no importable module")
            return pickle.dumps((ids, policies, data, str(run_dir.path), needed, cache_tag))
        except Exception as err:  # noqa: BLE001 - any reason: the thread does the same work
            self._say(
                "the off-policy estimates train in a thread of this process (the policies or "
                f"data cannot go to a child process: {' '.join(str(err).split())[:120]})"
            )
            return None

    def due(self, started: int, options: RunOptions, *, final: bool = False) -> bool:
        """Whether the estimates join now (waiting for them if they are not in yet).

        With `ope_wait < 1` they join once `started` episodes reach `floor(ope_wait *
        budget)`, never before, even when they are in sooner (cached, or a fast estimator),
        so a run, a rerun over warm caches and a resumed run choose the same episodes; at
        the end of a shorter run (`final`) they join for the report. With `ope_wait=1`
        they join at the first step after they land and never hold the run: at its end
        the background is stopped and `False` returned.
        """
        if options.ope_wait >= 1.0:
            if not self.done() and final:  # never wait: reported without them
                self.close()
            return self.done() and self._pool_open
        if not final and started < options.episodes_before_ope:
            return False
        if not self.done():
            self._say(f"waiting for the off-policy estimates ({started} episode(s) started)")
            self.waited_from = time.perf_counter()
        return True

    def arrival(self, returns_before: int, run_start: float) -> dict[str, Any]:
        """When they arrived, for the store and the report (after :meth:`result`)."""
        now = time.perf_counter()
        waited = 0.0 if self.waited_from is None else now - self.waited_from
        note = {
            "seconds": round(now - run_start, 3),
            "returns_before": int(returns_before),
            "waited_s": round(waited, 3),
            "where": self.where,
        }
        self._say(
            f"off-policy estimates joined the posterior after {returns_before} return(s), "
            f"{note['seconds']:.0f} s into the run"
        )
        return note

    def note(self) -> str:
        """`"; FQE ...: 35%, about 2 min left"` while a child trains them, else `""`."""
        if (self._proc is None and self._remote is None) or self.done():
            return ""
        run_dir = self._args[3]
        said = read_progress(run_dir.ope_progress_file, since=self.wall_started)
        return "" if said is None else f"; {said}"

    def done(self) -> bool:
        """Whether the background work has ended (:meth:`result` says how)."""
        if self._proc is not None:
            return self._proc.poll() is not None
        if self._remote is not None:
            return bool(self._remote.done())
        return self._future is None or self._future.done()

    def result(self, timings: dict[str, float]) -> Estimates:
        """The estimates, waiting for them; the seconds the background took go to `timings`.

        A child process that failed is followed by the same work in the foreground, with
        a warning naming the reason (the tail of its standard error).
        """
        try:
            out = self._wait()
        finally:
            timings["ope_background_s"] = time.perf_counter() - self.started
            self.close()
        return out

    def _wait(self) -> Estimates:
        ids, policies, data, run_dir, settings, cache_tag = self._args
        if self._proc is None and self._remote is None:
            assert self._future is not None, "result() after close()"
            return self._future.result()
        why = self._wait_child() if self._proc is not None else self._wait_remote()
        found = None
        if not why:
            found = ope_estimates(
                ids, policies, data, run_dir, settings, progress=False, cache_tag=cache_tag,
                say=_quiet, timings={}, cached_only=True,
            )  # fmt: skip
        if found is not None:
            return found
        warnings.warn(
            f"The off-policy estimates failed in their background {self.where} "
            f"({why or 'none in the caches'}); estimating them in this process.",
            RuntimeWarning,
            stacklevel=3,
        )
        self.where = "foreground"
        return _work(self._args, self._say, {})

    def _wait_child(self) -> str:
        """Wait for the child; `""`, or why it failed."""
        assert self._proc is not None
        code = self._proc.wait()
        self._fed.result()
        return "" if code == 0 else f"exit {code}: {self._child_error()}"

    def _wait_remote(self) -> str:
        """Wait for the remote task and write the caches it sends back; `""`, or why not."""
        try:
            files = self._remote.result()
        except Exception as err:  # noqa: BLE001 - any failure: the foreground does the work
            return f"{type(err).__name__}: {' '.join(str(err).split())[:200]}"
        for name, content in files.items():
            if name in cache_files():  # JSON, and tensors read with weights_only=True
                atomic_write_bytes(self._args[3].path / name, content)
        return ""

    def _child_error(self) -> str:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip().splitlines()
        return " ".join(" ".join(text[-3:]).split())[:300] or "no message"

    def close(self) -> None:
        """Stop the background work (a child process is killed) and free its resources.

        A thread cannot be stopped: it finishes its estimates, which land in the cache.
        Calling it again does nothing.
        """
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
            self._proc.wait()
            self._writer.shutdown(wait=True)
            self._stderr.close()
            self._proc = None
            self._args[3].ope_progress_file.unlink(missing_ok=True)
        if self._thread is not None:
            self._thread.shutdown(wait=False, cancel_futures=True)
            self._thread = None
        if self._remote is not None:
            self._remote.cancel()
            self._remote = None
            self._args[3].ope_progress_file.unlink(missing_ok=True)
        self._future = None


if __name__ == "__main__":
    _child_main()
