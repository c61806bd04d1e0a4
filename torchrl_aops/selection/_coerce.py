"""The selector's inputs, normalised once at the door: tensors checked, or a clear error.

What :class:`~torchrl_aops.selection.selector.ActivePolicySelector` is given (OPE
estimates, their standard errors, returns, names, a new policy's distances, the
support distances, the config with its overrides) becomes a float64 tensor or a
checked value here; nothing else in the selector handles a raw input.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch
from gpytorch.kernels import Kernel

from ..errors import ArgumentError, ArgumentTypeError
from .config import CUSTOM_KERNEL, SelectorConfig
from .observations import MAX_ABS_RETURN, PolicyObservations, check_return

# The arguments of ActivePolicySelector that are data, not settings.
DATA_ARGUMENTS = ("distances", "ope", "ope_stderr", "names", "ope_support")
# Returns and OPE values are squared inside the models (scatter, standardisation): beyond this
# magnitude float64 overflows, so larger values are refused instead of poisoning the posterior.
MAX_ABS_VALUE = MAX_ABS_RETURN


def vector(x, name: str, length: int | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to("cpu", torch.float64)
    else:
        try:
            t = torch.as_tensor(np.asarray(x, dtype=np.float64))
        except (TypeError, ValueError) as err:
            raise ArgumentTypeError(
                f"Expected `{name}` to be a tensor or array of numbers, got {type(x).__name__}."
            ) from err
    return t


def check_magnitude(t: torch.Tensor, name: str) -> None:
    big = t.abs() > MAX_ABS_VALUE  # nan compares False
    if bool(big.any()):
        v = float(t[big].flatten()[0])
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_VALUE:g}, got {v:g}: values this "
            "large cannot be represented once squared; rescale them (e.g. the reward)."
        )


def ope_matrix(ope, k: int, name: str) -> torch.Tensor:
    t = vector(ope, name, k)
    if t.ndim == 1:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[1] != k:
        raise ArgumentError(
            f"Expected `{name}` of shape ({k},) or (M, {k}) for {k} policies, got shape "
            f"{tuple(t.shape)}."
        )
    if bool(torch.isinf(t).any()):
        raise ArgumentError(
            f"Expected `{name}` to be finite (nan marks a missing estimate), got inf."
        )
    check_magnitude(t, name)
    return t.clone()


def stderr_matrix(stderr, ope: torch.Tensor | None, name: str = "ope_stderr") -> torch.Tensor:
    if ope is None:
        raise ArgumentError("Got `ope_stderr` without `ope`; pass the OPE estimates too.")
    t = ope_matrix(stderr, ope.shape[1], name)
    if t.shape != ope.shape:
        raise ArgumentError(
            f"Expected `{name}` with the shape of `ope` {tuple(ope.shape)}, got {tuple(t.shape)}."
        )
    if bool((t < 0).any()):
        raise ArgumentError(f"Expected `{name}` >= 0, got negative entries.")
    return t


def return_of(value, k: int) -> float:
    """A return as a float, or a clear error (nothing recorded): the one rule for returns."""
    return check_return(value, of=f"policy {k}")


def distance_row(distances, k: int) -> torch.Tensor:
    """The `(K,)` distances of a new policy to the K others (a `(K + 1,)` row ends with 0)."""
    row = vector(distances, "distances", k).flatten()
    if row.numel() == k + 1:
        if abs(float(row[-1])) > 1e-8:
            raise ArgumentError(
                "Expected the last entry of `distances` (self-distance) to be 0, got "
                f"{float(row[-1])}."
            )
        row = row[:k]
    if row.numel() != k:
        raise ArgumentError(f"Expected `distances` of length {k} (or {k + 1}), got {row.numel()}.")
    if not bool(torch.isfinite(row).all()) or bool((row < 0).any()):
        raise ArgumentError("Expected `distances` to be finite and non-negative.")
    return row


def resolve_config(
    config: SelectorConfig | None, overrides: dict[str, Any]
) -> tuple[SelectorConfig, Kernel | None]:
    """The selector's config (`config` with `overrides`) and its GPyTorch kernel, if any."""
    if config is not None and not isinstance(config, SelectorConfig):
        raise ArgumentTypeError(
            f"Expected `config` to be a SelectorConfig or None, got {type(config).__name__}; "
            "SelectorConfig.from_dict(options) reads a dict."
        )
    fields = SelectorConfig.__dataclass_fields__
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ArgumentTypeError(
            f"ActivePolicySelector() got unexpected keyword arguments {unknown}; expected the "
            f"data arguments {list(DATA_ARGUMENTS)}, `config`, or fields of SelectorConfig "
            f"{sorted(fields)}."
        )
    kernel = overrides.get("kernel")
    if isinstance(kernel, Kernel):
        overrides = {**overrides, "kernel": CUSTOM_KERNEL}
        kernel = copy.deepcopy(kernel)  # a private copy: its parameters are fitted
    elif kernel is not None and not isinstance(kernel, str):
        raise ArgumentTypeError(
            "Expected `kernel` to be a kernel name or a gpytorch.kernels.Kernel, got "
            f"{type(kernel).__name__}."
        )
    elif kernel == CUSTOM_KERNEL:
        raise ArgumentError("Pass the GPyTorch kernel object itself as `kernel`, not 'custom'.")
    else:
        kernel = None
    config = (
        SelectorConfig(**overrides) if config is None else dataclasses.replace(config, **overrides)
    )
    if config.kernel == CUSTOM_KERNEL and kernel is None:
        raise ArgumentError(
            "Expected the GPyTorch kernel object as `kernel=` with a config whose kernel is "
            "'custom', got none; pass ActivePolicySelector(..., config=config, kernel=my_kernel)."
        )
    return config, kernel


def check_support(config: SelectorConfig, support, k: int, has_ope: bool) -> torch.Tensor | None:
    """The `(K,)` `ope_support` as a tensor (or None), checked against `config.ope_trust`."""
    kind = config.ope_trust
    support_t = None
    if support is not None:
        support_t = vector(support, "ope_support", k).flatten()
        if support_t.numel() != k:
            raise ArgumentError(
                f"Expected `ope_support` of shape ({k},) for {k} policies, got shape "
                f"{tuple(support_t.shape)}."
            )
        if not bool(torch.isfinite(support_t).all()) or bool((support_t < 0).any()):
            raise ArgumentError(
                f"Expected `ope_support` to be finite and >= 0, got {support_t.tolist()}."
            )
    if "support" in kind and support_t is None:
        raise ArgumentError(
            f"Expected `ope_support` (one distance from the data per policy) with "
            f"ope_trust={kind!r}, got None."
        )
    if kind != "shared" and not has_ope:
        raise ArgumentError(
            f"Expected `ope` with ope_trust={kind!r} (it scales the OPE noise), got None."
        )
    return support_t


def check_names(names, k: int) -> list[str]:
    """The K policy names (default: the indices as strings), checked distinct."""
    if names is None:
        return [str(i) for i in range(k)]
    names = list(names)
    if len(names) != k:
        raise ArgumentError(f"Expected {k} `names`, one per policy, got {len(names)}.")
    if not all(isinstance(n, str) for n in names):
        raise ArgumentTypeError("Expected `names` to be strings.")
    if len(set(names)) != k:
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ArgumentError(f"Expected distinct `names`, got duplicates {dup}.")
    return names


def new_ope_column(
    obs: PolicyObservations, ope, ope_stderr
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The `(M,)` OPE estimates (nan: missing) and standard errors of a new policy of `obs`."""
    m = obs.num_sources
    if ope is None:
        col = torch.full((m,), float("nan"), dtype=torch.float64)
    else:
        if m == 0:
            raise ArgumentError(
                "This selector was built without OPE; pass `ope=None` for new policies."
            )
        col = vector(ope, "ope", m).flatten()
        if col.numel() != m or bool(torch.isinf(col).any()):
            raise ArgumentError(f"Expected `ope` with {m} finite value(s), got {col.tolist()}.")
        check_magnitude(col, "ope")
    err_col = None
    if ope_stderr is not None:
        if obs.ope_stderr is None:
            raise ArgumentError("This selector has no `ope_stderr`; pass `ope_stderr=None`.")
        err_col = vector(ope_stderr, "ope_stderr", m).flatten()
        if err_col.numel() != m or bool((err_col < 0).any()) or bool(torch.isinf(err_col).any()):
            raise ArgumentError(
                f"Expected `ope_stderr` with {m} finite value(s) >= 0 (nan: unknown), got "
                f"{err_col.tolist()}."
            )
        check_magnitude(err_col, "ope_stderr")
    return col, err_col
