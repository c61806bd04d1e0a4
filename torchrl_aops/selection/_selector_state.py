"""The selector's versioned state: what a `state_dict` holds, and how an old one is read.

The layout of :meth:`~torchrl_aops.selection.selector.ActivePolicySelector.state_dict`
(its version and keys), the config of a saved state (states of versions 1-3 continue
as the model that wrote them), the model's own state, and the observation log.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

import numpy as np
import torch
from gpytorch.kernels import Kernel

from ..errors import ArgumentError, ArgumentTypeError
from ._coerce import check_names, check_support, ope_matrix, return_of, stderr_matrix
from .config import CUSTOM_KERNEL, SelectorConfig, make_model
from .distances import as_distance_matrix
from .models.base import PolicyModel
from .models.gp import GPPriors
from .models.trust import TrustPriors
from .observations import PolicyObservations

# 3: the GP's priors have a nugget; states of 1 and 2 were written by a GP without one.
# 4: ... and an OPE bias (`GPPriors.ope_bias`); states of 1-3 were written without one.
STATE_VERSION = 4
STATE_KEYS = (
    "version",
    "config",
    "priors",
    "distances",
    "names",
    "ope",
    "ope_stderr",
    "history",
    "model",
    "fitted",
    "dirty",
    "rng",
)
# A state keeps the config's fields in "config", but for these, which it keeps in "priors" and
# "trust" (the layout of 0.1); "variance_bandwidth" and "fit_policies" are absent in early states.
STATE_OUTSIDE_CONFIG = ("priors", "ope_trust", "trust_priors")
STATE_CONFIG_FIELDS = frozenset(
    f.name for f in dataclasses.fields(SelectorConfig) if f.name not in STATE_OUTSIDE_CONFIG
)
STATE_CONFIG_OPTIONAL = frozenset({"variance_bandwidth", "fit_policies"})


def is_distance_buffer(name: str) -> bool:
    """Whether a model state entry is a copy of the `(K, K)` policy distances."""
    return name.rsplit(".", 1)[-1] in ("distances", "policy_distances")


def config_of_state(state: dict) -> tuple[SelectorConfig, Any]:
    """The config of a saved state, and its saved `ope_support` (unchecked)."""
    raw = state["config"]
    if not isinstance(raw, dict):
        raise ArgumentTypeError(f"Expected `config` to be a dict, got {type(raw).__name__}.")
    missing = sorted(STATE_CONFIG_FIELDS - STATE_CONFIG_OPTIONAL - set(raw))
    if missing:
        raise ArgumentError(f"Expected selector options {missing} in `config`.")
    unknown = sorted(set(raw) - STATE_CONFIG_FIELDS)
    if unknown:
        raise ArgumentError(f"Unknown selector options {unknown} in `config`.")
    priors = state["priors"]
    if priors is not None and not isinstance(priors, (dict, GPPriors)):
        raise ArgumentTypeError(
            f"Expected `priors` as a dict or None, got {type(priors).__name__}."
        )
    if state.get("version") in (1, 2, 3) and raw.get("model", "gp") == "gp":
        # Written by a GP without a nugget (1, 2; by default none in 3 either) or an OPE bias
        # (1-3), whose default OPE-noise prior was (1.0, 5.0): it continues as that model did.
        if priors is None:
            priors = GPPriors(nugget=None, ope_bias=None, ope_noise=(1.0, 5.0))
        elif isinstance(priors, dict):
            priors = {"nugget": None, "ope_bias": None, **priors}
    trust = state.get("trust") or {"kind": "shared"}  # absent before 0.2
    if not isinstance(trust, dict):
        raise ArgumentTypeError(f"Expected `trust` as a dict or None, got {type(trust).__name__}.")
    tp = trust.get("priors")
    options = {
        **raw,
        "priors": priors,
        "ope_trust": trust.get("kind"),
        "trust_priors": None if tp is None else TrustPriors(tuple(tp[0]), float(tp[1])),
    }
    return SelectorConfig.from_dict(options), trust.get("support")


def load_model_state(
    model: PolicyModel, model_state, config: SelectorConfig, k: int, *, with_distances
) -> None:
    """Load a saved model state into the model just made for it (a clear error if it misfits).

    `with_distances` is the state's own distances (None: saved without them, so the model's
    copies of the distances are those it was just made with).
    """
    if model_state is None:  # version 1 of the independent model
        model_state = {}
    if not isinstance(model_state, dict) or not all(
        isinstance(v, torch.Tensor) for v in model_state.values()
    ):
        raise ArgumentTypeError("Expected `model` as a dict of tensors in the selector state_dict.")
    if with_distances is None:
        model_state = dict(model_state)
        for name, t in model.state_dict().items():
            if is_distance_buffer(name):
                model_state.setdefault(name, t)
    try:
        model.load_state_dict(model_state)
    except (KeyError, RuntimeError, ValueError) as err:
        raise ArgumentError(
            f"The `model` state does not fit a {config.model!r} model of {k} policies "
            f"with kernel {config.kernel!r}: {err}"
        ) from None


def check_history(history, k: int) -> list[tuple[int, float]]:
    """The observation log of a state (version 2: two tensors; version 1: pairs)."""
    if isinstance(history, dict):
        policy, value = history.get("policy"), history.get("value")
        if not isinstance(policy, torch.Tensor) or not isinstance(value, torch.Tensor):
            raise ArgumentTypeError("Expected `history` as tensors 'policy' and 'value'.")
        if policy.ndim != 1 or policy.shape != value.shape or policy.is_floating_point():
            raise ArgumentError(
                "Expected `history` with 1-d integer 'policy' and 'value' of one length, "
                f"got shapes {tuple(policy.shape)} and {tuple(value.shape)}."
            )
        pairs = list(zip(policy.tolist(), value.double().tolist(), strict=True))
    elif isinstance(history, (list, tuple)):
        pairs = []
        for entry in history:
            if not isinstance(entry, (list, tuple)) or len(entry) != 2:
                raise ArgumentError(f"Expected `history` entries (policy, return), got {entry!r}.")
            pairs.append(tuple(entry))
    else:
        raise ArgumentTypeError(f"Expected `history` as a dict of tensors, got {type(history)}.")
    out = []
    for j, (i, v) in enumerate(pairs):
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, numbers.Integral):
            raise ArgumentTypeError(f"Expected an int policy in `history` entry {j}, got {i!r}.")
        if not 0 <= int(i) < k:
            raise ArgumentError(f"Expected `history` policies in [0, {k}), got {i} in entry {j}.")
        try:
            out.append((int(i), return_of(v, int(i))))
        except (TypeError, ValueError) as err:
            raise type(err)(f"Bad return in `history` entry {j}: {err}") from None
    return out


@dataclasses.dataclass(frozen=True)
class Restored:
    """What a checked state restores: the selector's fields, all built before any is assigned."""

    config: SelectorConfig
    support: torch.Tensor | None
    distances: torch.Tensor
    names: list[str]
    obs: PolicyObservations
    history: list[tuple[int, float]]
    model: PolicyModel
    fitted: bool
    dirty: bool
    generator: torch.Generator


def restore(state: dict, distances, kernel: Kernel | None) -> Restored:
    """Check a selector `state` (see :meth:`ActivePolicySelector.load_state_dict`) and build
    what it restores; `kernel`: the selector's own GPyTorch kernel, if any."""
    if not isinstance(state, dict):
        raise ArgumentTypeError(
            f"Expected a selector state_dict (a dict), got {type(state).__name__}."
        )
    version = state.get("version")
    if version not in (1, 2, 3, STATE_VERSION):
        raise ArgumentError(
            f"Expected a selector state_dict of version 1, 2, 3 or {STATE_VERSION}, got "
            f"{version!r}."
        )
    missing = [key for key in STATE_KEYS if key not in state]
    if missing:
        raise ArgumentError(f"Expected keys {missing} in the selector state_dict.")
    config, saved_support = config_of_state(state)
    if config.kernel == CUSTOM_KERNEL and kernel is None:
        raise ArgumentError(
            "This state was saved by a selector with a custom GPyTorch kernel; build the "
            "selector with a kernel of the same structure (`kernel=`) to load it."
        )
    if (state["distances"] is None) == (distances is None):
        raise ArgumentError(
            "Expected `distances` exactly when the state was saved without them "
            f"(state_dict(distances=False)); the state has "
            f"{'none' if state['distances'] is None else 'its own'} and "
            f"{'none were' if distances is None else 'distances were'} given."
        )
    distances = as_distance_matrix(state["distances"] if distances is None else distances)
    k = distances.shape[0]
    names = check_names(state["names"], k)
    if not isinstance(state["ope"], torch.Tensor):
        raise ArgumentTypeError(f"Expected `ope` as a tensor, got {type(state['ope']).__name__}.")
    ope = ope_matrix(state["ope"], k, "ope")
    stderr = state["ope_stderr"]
    stderr = None if stderr is None else stderr_matrix(stderr, ope)
    history = check_history(state["history"], k)
    for key in ("fitted", "dirty"):
        if not isinstance(state[key], (bool, np.bool_)):
            raise ArgumentTypeError(
                f"Expected `{key}` to be a bool, got {type(state[key]).__name__}."
            )
    generator = torch.Generator()
    try:
        generator.set_state(state["rng"])
    except (TypeError, RuntimeError, ValueError) as err:
        raise ArgumentError(f"Expected `rng` to be a torch.Generator state: {err}") from None
    obs = PolicyObservations.empty(k, ope=ope, ope_stderr=stderr)
    for i, v in history:
        obs.add_return(i, v)
    support = check_support(config, saved_support, k, bool(obs.num_sources))
    model = make_model(
        config,
        distances,
        num_ope_sources=obs.num_sources,
        support=support,
        kernel=kernel if config.kernel == CUSTOM_KERNEL else None,
    )
    load_model_state(model, state["model"], config, k, with_distances=state["distances"])
    return Restored(
        config=config,
        support=support,
        distances=distances,
        names=names,
        obs=obs,
        history=history,
        model=model,
        fitted=bool(state["fitted"]),
        dirty=bool(state["dirty"]),
        generator=generator,
    )
