"""From flags to the library's values: `KEY=VALUE` items, bounds, backends, datasets, settings.

:data:`SETTING_FLAGS` says which flag sets which field of the run's settings
(:mod:`torchrl_aops.workflow.settings`), once: a refused value is reported under its flag.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from ...errors import ArgumentError


def _key_values(values: list[str] | None, flag: str, example: str | None = None) -> dict[str, Any]:
    """`KEY=VALUE` items (JSON values, else strings; lists as tuples)."""
    out: dict[str, Any] = {}
    for item in values or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            hint = f" (e.g. {example})" if example else ""
            raise typer.BadParameter(f"expected KEY=VALUE{hint}, got {item!r}", param_hint=flag)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = tuple(value) if isinstance(value, list) else value
    return out


def _ope_options(values: list[str] | None) -> dict[str, dict[str, Any]]:
    """`--ope-option NAME.KEY=VALUE` items, by source name (RunSettings checks the names)."""
    out: dict[str, dict[str, Any]] = {}
    for key, value in _key_values(values, "--ope-option", "mysource.alpha=0.5").items():
        name, dot, setting = key.partition(".")
        if not dot or not name or not setting:
            raise typer.BadParameter(
                f"expected NAME.KEY=VALUE (a source's name, then its setting), got {key!r}",
                param_hint="--ope-option",
            )
        out.setdefault(name, {})[setting] = value
    return out


def _fqe_options(values: list[str] | None, gamma: float, seed: int) -> dict[str, Any]:
    """`--fqe-option KEY=VALUE` items as FQE settings, all checked before any work."""
    from ...offline.fqe import FQEConfig

    try:
        options = FQEConfig.parse_options(values or [])
        for key, flag in (("gamma", "--gamma"), ("seed", "--seed")):
            if key in options:
                raise ArgumentError(
                    f"expected {key} set by {flag}, got {key}={options[key]!r} here"
                )
        FQEConfig(**options, gamma=gamma, seed=seed)
    except (TypeError, ValueError) as err:
        msg = str(err)
        raise typer.BadParameter(msg[:1].lower() + msg[1:], param_hint="--fqe-option") from None
    return options


def _bounds(value: str | None, flag: str) -> tuple[float, float] | None:
    """`LOW,HIGH` as two floats (RunOptions checks them), or a BadParameter naming `flag`."""
    if value is None:
        return None
    parts = value.split(",")
    try:
        low, high = (float(p) for p in parts)
    except ValueError:
        raise typer.BadParameter(
            f"expected LOW,HIGH (two numbers, e.g. 0,1000), got {value!r}", param_hint=flag
        ) from None
    return low, high


def _backend_options(
    backend: str,
    address: str | None,
    episode_timeout: float | None,
    connect_timeout: float | None = None,
):
    given = (
        ("address", address),
        ("episode_timeout", episode_timeout),
        ("connect_timeout", connect_timeout),
    )
    options = {k: v for k, v in given if v}
    if options and backend != "ray":
        flags = " and ".join(f"--{k.replace('_', '-')}" for k in options)
        raise typer.BadParameter(
            f"{flags} {'need' if len(options) > 1 else 'needs'} --backend ray",
            param_hint="--backend",
        )
    return options or None


# Which flag sets which field of the run's settings (workflow.settings): the one place
# that says it. A refused value names its flag.
SETTING_FLAGS: dict[str, str] = {
    # RunSettings: must match on --resume.
    "env": "--env",
    "gamma": "--gamma",
    "seed": "--seed",
    "num_states": "--num-states",
    "max_steps": "--max-steps",
    "fqe": "--fqe-option",
    "selector": "--selector-option or --ope-trust or --return-noise",
    "ope": "--ope",
    "model": "--model-option",
    "ope_options": "--ope-option",
    "trust_feature": "--trust-feature",
    # RunOptions: may change on --resume.
    "budget": "--budget",
    "workers": "--workers",
    "backend": "--backend",
    "backend_options": "--address",
    "stop_when_confident": "--stop-when-confident",
    "tolerance": "--tolerance",
    "stop_rule": "--stop-rule",
    "return_bounds": "--return-bounds",
    "progress": "--progress",
    "deploy": "--deploy",
    "must_beat": "--must-beat",
    "confidence": "--confidence",
    "ope_wait": "--ope-wait",
}


# The flag of each name an error may give as its `argument`: the settings', then the inputs'.
_FLAG_OF: dict[str, str] = {
    **SETTING_FLAGS,
    # The recorded names of settings (the store's config, `select_checkpoints`'s arguments).
    "selector_kwargs": SETTING_FLAGS["selector"],
    "fqe_kwargs": SETTING_FLAGS["fqe"],
    "model_kwargs": SETTING_FLAGS["model"],
    "dataset": "--dataset",
    "data": "--dataset",
    "policy_factory": "--policy-factory",
    "logger_dir": "--logger-dir",
}


def _settings(cls: type, **values: Any) -> Any:
    """`cls(**values)` (a settings dataclass), a refused field reported under its flag."""
    from ..settings import SettingError

    try:
        return cls(**values)
    except SettingError as err:
        message = str(err)
        for name, option in SETTING_FLAGS.items():  # every setting it names, by its flag
            message = message.replace(f"`{name}`", option)
        flag = SETTING_FLAGS.get(err.field, err.field)
        raise typer.BadParameter(message, param_hint=flag) from None


def _dataset_options(
    mcap_spec: Path | None,
    strict: bool,
    progress: bool = False,
    dataset_option: list[str] | None = None,
    dataset_download: bool = False,
) -> dict:
    extra = _key_values(dataset_option, "--dataset-option", "root=/data/minari")
    if dataset_download:
        extra["download"] = True
    if mcap_spec is None and not strict:
        return extra
    return {"spec": mcap_spec, "strict": strict or None, "progress": progress or None, **extra}


def _dataset(
    dataset: str,
    mcap_spec: Path | None,
    strict: bool,
    dataset_option: list[str] | None = None,
    dataset_download: bool = False,
):
    from ..datasets import resolve_dataset

    options = _dataset_options(mcap_spec, strict, False, dataset_option, dataset_download)
    return resolve_dataset(dataset, options=options)


_SELECTOR_FLAGS = {"ope_trust": "--ope-trust", "noise": "--return-noise", "seed": "--seed"}


def _selector_settings(options: list[str] | None = None, **chosen: str | None) -> dict[str, Any]:
    """The selector settings the flags chose: `--selector-option KEY=VALUE` items (fields of
    SelectorConfig) and the flags of their own (`chosen`: `ope_trust`, `noise`); RunSettings
    checks them before any work (a refused one is reported under the selector's flags)."""
    items = _key_values(options, "--selector-option", "sqrt_beta=3")
    for key in items:
        if key in _SELECTOR_FLAGS:
            raise typer.BadParameter(
                f"expected {key} set by {_SELECTOR_FLAGS[key]}, got {key}={items[key]!r} here",
                param_hint="--selector-option",
            )
    items.update({name: value for name, value in chosen.items() if value is not None})
    return items
