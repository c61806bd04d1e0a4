"""A selection run seen through a TorchRL logger: the posterior after every return, then the report.

After every return a run takes one *trace entry* (:func:`trace_entry`): the
recommended candidate, its posterior mean and standard deviation, its posterior
probability of being the best, the expected regret of recommending it, and the
budget used. The entry is written to the run's state (so `report.json` has every
one, across kills and resumes) and, with a logger, logged as scalars at step
`step` (the number of returns so far) under `aops/<key>` (:data:`TRACE_SCALARS`).
At the end the logger gets the report's table (text) and `report.png` (an image),
where its backend takes them.

:class:`SelectionLogger` wraps any :class:`torchrl.record.loggers.Logger`;
:func:`make_logger` builds one by kind (`csv`, `tensorboard`, `wandb`, `mlflow`,
`trackio`: those in :func:`logger_kinds`, refused with the pip command when the
backend package is missing). A logger is not a recorder: it gets no episode
trajectories, so it works with every rollout backend, Ray included.

Examples:
    >>> import tempfile, torch
    >>> from torchrl.record.loggers import CSVLogger
    >>> from torchrl_aops import ActivePolicySelector
    >>> sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), ope=[1.0, 2.0])
    >>> sel.observe(1, 2.5)
    >>> entry = trace_entry(sel, step=1, budget=10)
    >>> entry["recommended"], entry["budget_used"], entry["budget"]
    ('1', 1, 10)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     log = SelectionLogger(CSVLogger("run", log_dir=d))
    ...     log.log_step(entry)
    ...     open(f"{d}/run/scalars/aops/budget_used.csv").read()
    '1,1.0\\n'
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import ArgumentError, ArgumentTypeError

__all__ = [
    "LOGGER_KINDS",
    "LOGGER_PACKAGES",
    "TRACE_SCALARS",
    "SelectionLogger",
    "check_logger_kind",
    "logger_kinds",
    "make_logger",
    "trace_entry",
]

# The logger kinds of `torchrl.record.loggers.get_logger`, and the package each needs.
LOGGER_KINDS = ("csv", "tensorboard", "wandb", "mlflow", "trackio")
LOGGER_PACKAGES: dict[str, str | None] = {
    "csv": None,
    "tensorboard": "tensorboard",
    "wandb": "wandb",
    "mlflow": "mlflow",
    "trackio": "trackio",
}

# The numbers of a trace entry that a logger gets, each as the scalar `<prefix>/<key>`.
TRACE_SCALARS = (
    "recommended_index",
    "qualifies",
    "posterior_mean",
    "posterior_std",
    "probability_best",
    "expected_regret",
    "budget_used",
    "budget",
    "episode_return",
)


def logger_kinds() -> tuple[str, ...]:
    """The kinds of :data:`LOGGER_KINDS` that the installed TorchRL has a logger for.

    Read from TorchRL's files (`torchrl/record/loggers/<kind>.py`), without importing it.
    """
    spec = importlib.util.find_spec("torchrl")
    if spec is None or spec.origin is None:
        return ()
    loggers = Path(spec.origin).parent / "record" / "loggers"
    return tuple(kind for kind in LOGGER_KINDS if (loggers / f"{kind}.py").is_file())


def check_logger_kind(kind: str, *, name: str = "logger") -> str:
    """`kind` if it can be built here, before any work (nothing is imported or created).

    Raises:
        ValueError: `kind` is not one of :func:`logger_kinds`, or its backend package is
            not installed (the message says what to `pip install`).
    """
    kinds = logger_kinds()
    if not isinstance(kind, str) or kind not in kinds:
        raise ArgumentError(f"Expected `{name}` to be one of {', '.join(kinds)}, got {kind!r}.")
    package = LOGGER_PACKAGES[kind]
    if package is not None and importlib.util.find_spec(package) is None:
        raise ArgumentError(
            f"Expected the {package!r} package for `{name}` {kind!r}; it is not installed: "
            f"pip install {package}"
        )
    return kind


def make_logger(kind: str, log_dir: str | os.PathLike, exp_name: str) -> Any:
    """A TorchRL logger of `kind` writing under `log_dir`, experiment `exp_name`.

    `csv` and `tensorboard` write `log_dir/exp_name/`, `wandb` keeps its files in
    `log_dir` (offline with `WANDB_MODE=offline`), `mlflow` tracks to `file://log_dir`,
    `trackio` logs to the project `torchrl_aops` (its own directory, `TRACKIO_DIR`).

    Raises:
        ValueError: see :func:`check_logger_kind`.
    """
    from torchrl.record.loggers import get_logger

    kind = check_logger_kind(kind)
    directory = str(Path(log_dir).expanduser().absolute())
    options: dict[str, Any] = {
        "wandb": {"wandb_kwargs": {"project": "torchrl_aops"}},
        "trackio": {"trackio_kwargs": {"project": "torchrl_aops"}},
    }.get(kind, {})
    return get_logger(kind, directory, str(exp_name), **options)


def trace_entry(
    selector: Any,
    *,
    step: int,
    budget: int | None = None,
    candidate: str | None = None,
    episode_return: float | None = None,
    decision: Mapping[str, Any] | None = None,
    budget_used: int | None = None,
) -> dict[str, Any]:
    """What the run reports after a return: the recommendation and its posterior.

    Args:
        selector: the selector, with the return observed.

    Keyword Args:
        step: returns recorded so far, retracted ones included (the logger's step: it
            never repeats).
        budget: the run's budget; left out when `None`.
        candidate: the candidate whose return it was, and `episode_return` its value.
        decision: the deploy rule's decision now (`selection.posterior.deploy_decision`), for
            a run that deploys by another rule than the posterior mean's arg-max: the
            recommendation is then its candidate and the expected regret its own. When
            no candidate clears the bar, `recommended` and `recommended_index` are
            `None` and so are the candidate's posterior numbers.
        budget_used: the returns that count against the budget (retracted ones do not);
            `step` when `None`.

    Returns:
        `step`, `recommended_index`, `recommended` (its name), `posterior_mean`,
        `posterior_std`, `probability_best`, `expected_regret`, `budget_used`, and
        `budget`, `candidate`, `episode_return` when given; with `decision`, also
        `deploy_rule` and `qualifies`.

    Examples:
        >>> import torch
        >>> from torchrl_aops import ActivePolicySelector
        >>> sel = ActivePolicySelector(1 - torch.eye(2), ope=[1.0, 2.0])
        >>> d = {"rule": "mean", "candidate": None, "qualifies": False, "expected_regret": 0.5}
        >>> e = trace_entry(sel, step=0, decision=d)
        >>> e["recommended"], e["posterior_mean"], e["qualifies"], e["expected_regret"]
        (None, None, False, 0.5)
    """
    mean, std = selector.posterior()
    pbest, regret = selector.probability_best_and_regret()
    k: int | None = int(mean.argmax())  # selector.recommend()
    extra: dict[str, Any] = {}
    if decision is not None:
        k, regret = decision["candidate"], decision["expected_regret"]
        extra = {"deploy_rule": str(decision["rule"]), "qualifies": bool(decision["qualifies"])}
    entry: dict[str, Any] = {
        "step": int(step),
        "recommended_index": k,
        "recommended": None if k is None else str(selector.names[k]),
        "posterior_mean": None if k is None else float(mean[k]),
        "posterior_std": None if k is None else float(std[k]),
        "probability_best": None if k is None else float(pbest[k]),
        "expected_regret": float(regret),
        "budget_used": int(step if budget_used is None else budget_used),
        **extra,
    }
    if budget is not None:
        entry["budget"] = int(budget)
    if candidate is not None:
        entry["candidate"] = str(candidate)
    if episode_return is not None:
        entry["episode_return"] = float(episode_return)
    return entry


def _backend(logger: Any) -> tuple[str, Any]:
    """The class name and the experiment of the logger behind `logger`'s `PrefixLogger` views."""
    while type(logger).__name__ == "PrefixLogger":
        logger = logger._logger
    return type(logger).__name__, getattr(logger, "experiment", None)


class SelectionLogger:
    """Logs a selection run's trace entries and final report to a TorchRL logger.

    Args:
        logger: a :class:`torchrl.record.loggers.Logger` (anything with
            `log_scalar(name, value, step)`).

    Keyword Args:
        prefix: the scalars' namespace (`aops/posterior_mean`, ...).
        owns: close the logger in :meth:`close` (it was made for the run).
    """

    def __init__(self, logger: Any, *, prefix: str = "aops", owns: bool = False) -> None:
        if not callable(getattr(logger, "log_scalar", None)):
            raise ArgumentTypeError(
                "Expected `logger` to be a TorchRL Logger (with log_scalar(name, value, step)), "
                f"got {type(logger).__name__}; build one with torchrl.record.loggers.get_logger "
                "or pass its kind ('csv', 'tensorboard', ...)."
            )
        self.logger = logger
        self.prefix = prefix.strip("/")
        self.owns = bool(owns)

    def _name(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def log_step(self, entry: Mapping[str, Any]) -> None:
        """Log the numbers of one trace entry (:data:`TRACE_SCALARS`) at its `step`; flush."""
        step = int(entry["step"])
        for key in TRACE_SCALARS:
            if entry.get(key) is not None:
                self.logger.log_scalar(self._name(key), float(entry[key]), step=step)
        self._flush()

    def log_report(self, data: Mapping[str, Any], plot: str | os.PathLike | None = None) -> None:
        """Log the report's table (markdown text) and `plot` (`report.png`) as an image.

        Each where the logger's backend takes it: text with TensorBoard, CSV (a file
        under `texts/`), W&B, MLflow and trackio; the image with TensorBoard, CSV (a
        copy under `images/`), W&B and MLflow. Others are skipped.
        """
        from .report import markdown_summary

        step = int(data.get("num_rollouts", 0))
        self._text(self._name("report"), markdown_summary(data), step)
        if plot is not None and Path(plot).is_file():
            self._image(self._name("report"), Path(plot), step)
        self._flush()

    def _text(self, name: str, text: str, step: int) -> bool:
        kind, experiment = _backend(self.logger)
        if kind in ("TensorboardLogger", "CSVLogger"):
            experiment.add_text(name, text, global_step=step)
        elif kind == "WandbLogger":
            import html

            import wandb

            experiment.log({name: wandb.Html(f"<pre>{html.escape(text)}</pre>")})
        elif kind == "MLFlowLogger":
            import mlflow

            mlflow.log_text(text, f"{name}.md")
        elif kind == "TrackioLogger":
            self.logger.log_str(name, text, step=step)
        else:
            return False
        return True

    def _image(self, name: str, path: Path, step: int) -> bool:
        kind, experiment = _backend(self.logger)
        if kind == "TensorboardLogger":
            from matplotlib.image import imread

            experiment.add_image(name, imread(path), global_step=step, dataformats="HWC")
        elif kind == "CSVLogger":
            target = Path(experiment.log_dir) / "images" / f"{name}.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
        elif kind == "WandbLogger":
            import wandb

            experiment.log({name: wandb.Image(str(path))})
        elif kind == "MLFlowLogger":
            import mlflow

            mlflow.log_artifact(str(path), artifact_path=str(Path(name).parent))
        else:
            return False
        return True

    def _flush(self) -> None:
        flush = getattr(self.logger, "flush", None)  # TorchRL >= 0.15
        if callable(flush):
            flush()
        elif callable(getattr(getattr(self.logger, "experiment", None), "flush", None)):
            self.logger.experiment.flush()

    def close(self) -> None:
        """Flush; close the logger too if this object owns it (idempotent)."""
        self._flush()
        if not self.owns:
            return
        self.owns = False
        close = getattr(self.logger, "close", None)
        if callable(close):
            close()
        elif callable(getattr(getattr(self.logger, "experiment", None), "close", None)):
            self.logger.experiment.close()
