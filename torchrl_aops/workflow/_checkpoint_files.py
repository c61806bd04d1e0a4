"""How one checkpoint's policy weights are read: TorchRL checkpoints, trainer files, state_dicts.

Only the policy is read, into a fresh policy of the factory's architecture: the `policy`
component of a `torchrl.checkpoint` directory or archive (through the safe reader unless
the user trusts pickles), the actor weights of a legacy trainer file (under the prefix its
loss module gave them), or a plain `state_dict` file. A checkpoint that cannot be read or
does not fit raises `_Skip` with the reason, and the scan skips it.
"""

from __future__ import annotations

import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import nn

from ..errors import ArgumentError, MissingFileError
from ._safe_read import (
    OutsideRootError,
    PickleRefusedError,
    TruncatedFileError,
    check_inside,
    check_sizes,
    decode_state_schema,
    read_json,
    read_memmap_dir,
)

CandidateKind = Literal["torchrl", "trainer", "state_dict"]

_NESTED_POLICY_KEYS = ("policy", "policy_state_dict", "actor", "state_dict", "model_state_dict")
_LEGACY_PREFIXES = ("actor_network_params.", "policy.", "actor_network.", "actor.")


class _Skip(Exception):
    """Internal: this checkpoint is unusable for the stated reason."""


def _is_tensor_state_dict(obj: Any) -> bool:
    return (
        isinstance(obj, Mapping)
        and len(obj) > 0
        and all(isinstance(k, str) for k in obj)
        and all(isinstance(v, torch.Tensor) for v in obj.values())
    )


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _short(err: BaseException, limit: int = 300) -> str:
    text = " ".join(_ANSI.sub("", str(err)).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class CheckpointReader:
    """The reading methods of :class:`~torchrl_aops.workflow.checkpoints.CandidateSet`.

    A part of the set, not a set: it uses the set's root, factory and trust settings.
    """

    # The set's settings (set by `CandidateSet.__init__`).
    directory: Path
    policy_component: str
    legacy_prefix: str | None
    weights_only: bool
    trust_pickles: bool
    follow_symlinks: bool

    if TYPE_CHECKING:

        def _fresh_policy(self) -> nn.Module: ...  # `CandidateSet._fresh_policy`

    def _load_into_fresh(
        self, path: Path, kind: str
    ) -> tuple[nn.Module, CandidateKind, str, int | None]:
        policy = self._fresh_policy()
        if not self.follow_symlinks:
            try:
                check_inside(path, self.directory)
            except OutsideRootError as err:
                raise _Skip(str(err)) from err
        if kind == "torchrl":
            step = self._load_torchrl(policy, path)
            return policy, "torchrl", self.policy_component, step
        return (policy, *self._load_file(policy, path))

    def _load_torchrl(self, policy: nn.Module, path: Path) -> int | None:
        from torchrl.checkpoint import Checkpoint, CheckpointError

        try:
            manifest = Checkpoint.manifest(path)
        except (CheckpointError, OSError, TypeError, ValueError) as err:
            cause = err.__cause__
            raise _Skip(f"invalid torchrl checkpoint manifest ({_short(cause or err)})") from err
        components = sorted(manifest["components"])
        if self.policy_component not in components:
            raise _Skip(
                f"no {self.policy_component!r} component in the checkpoint (components: "
                f"{components}); "
                "pass `policy_component=` with the right name"
            )
        record = manifest["components"][self.policy_component]
        if self.trust_pickles:
            self._load_torchrl_trusted(policy, path, record)
        else:
            try:
                state = self._read_component(path, record)
            except (PickleRefusedError, TruncatedFileError, OutsideRootError) as err:
                raise _Skip(str(err)) from err
            except (OSError, ValueError, TypeError, KeyError, zipfile.BadZipFile) as err:
                raise _Skip(
                    f"could not load the {self.policy_component!r} component ({_short(err)})"
                ) from err
            try:
                policy.load_state_dict(state)
            except Exception as err:
                raise _Skip(
                    f"could not load the {self.policy_component!r} component into the policy "
                    f"built by `policy_factory` ({_short(err)})"
                ) from err
        name = path.name.removesuffix(".torchrl")
        match = re.fullmatch(r".+-(\d+)", name)
        if match:
            return int(match.group(1))
        metadata = manifest.get("metadata") or {}
        for key in ("step", "collected_frames"):
            if isinstance(metadata.get(key), int):
                return metadata[key]
        return None

    def _read_component(self, path: Path, record: Mapping[str, Any]) -> Mapping[str, Any]:
        """The policy state dict of a `torchrl.checkpoint`, read as tensors and JSON only."""
        adapter = record.get("adapter")
        if adapter != "torchrl.state_dict":
            raise PickleRefusedError(
                path / record["path"],
                f"a component stored by adapter {adapter!r}, which only TorchRL's own loader reads",
            )
        if path.is_dir():
            outside = None if self.follow_symlinks else self.directory
            return self._read_component_dir(path / record["path"], root=outside)
        with tempfile.TemporaryDirectory(prefix="torchrl-aops-ckpt-") as tmp:
            with zipfile.ZipFile(path) as archive:  # a `.torchrl` archive
                for name in record["files"]:
                    member = Path(record["path"]) / name
                    if member.is_absolute() or ".." in member.parts:
                        raise ArgumentError(f"{path}: unsafe archive member {member}")
                    dest = Path(tmp) / member
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    with archive.open(member.as_posix()) as src, open(dest, "wb") as dst:
                        shutil.copyfileobj(src, dst)
            return self._read_component_dir(Path(tmp) / record["path"], root=None)

    def _read_component_dir(self, comp: Path, *, root: Path | None) -> Mapping[str, Any]:
        if (comp / "state.pt").is_file():
            check_inside(comp / "state.pt", root)
            try:
                return torch.load(comp / "state.pt", map_location="cpu", weights_only=True)
            except Exception as err:
                if "weights_only" in str(err):
                    raise PickleRefusedError(comp / "state.pt") from err
                raise
        state_dir = comp / "state"
        if not state_dir.is_dir():
            other = [comp / n for n in ("state.tdz", "state.tdc") if (comp / n).is_file()]
            if other:
                raise PickleRefusedError(
                    other[0], "a TensorDict archive, which only TorchRL's own loader reads"
                )
            raise MissingFileError(f"No state-dict payload was found below {comp}.")
        tensors = read_memmap_dir(state_dir, root=root)
        schema = read_json(comp / "state.json", root=root)
        return decode_state_schema(schema, tensors, comp / "state.json")

    def _load_torchrl_trusted(self, policy: nn.Module, path: Path, record: Mapping) -> None:
        from torchrl.checkpoint import Checkpoint

        if path.is_dir() and (path / record["path"] / "state").is_dir():
            try:  # TorchRL opens the memmaps writable: refuse short files first
                check_sizes(path / record["path"] / "state")
            except TruncatedFileError as err:
                raise _Skip(str(err)) from err
        try:
            result = Checkpoint(**{self.policy_component: policy}).load(
                path, components=[self.policy_component], strict="ignore"
            )
        except Exception as err:  # corrupt payloads raise from many layers
            raise _Skip(
                f"could not load the {self.policy_component!r} component ({_short(err)})"
            ) from err
        if self.policy_component in result.incompatible:
            raise _Skip(
                f"could not load the {self.policy_component!r} component into the policy built by "
                f"`policy_factory` ({_short(result.incompatible[self.policy_component])})"
            )

    def _load_file(self, policy: nn.Module, path: Path) -> tuple[CandidateKind, str, int | None]:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=self.weights_only)
        except Exception as err:
            hint = (
                "; it holds pickled objects: pass `trust_pickles=True` (CLI: --trust-pickles) "
                "only if you trust it"
                if self.weights_only and "weights_only" in str(err)
                else ""
            )
            raise _Skip(f"torch.load failed ({_short(err, 200)}){hint}") from err
        kind: CandidateKind = "state_dict"
        key = ""
        step = None
        if _is_tensor_state_dict(obj):
            state = obj
        elif isinstance(obj, Mapping) and isinstance(obj.get("loss_module"), Mapping):
            kind = "trainer"
            key = self._legacy_prefix(policy, obj["loss_module"])
            state = {k[len(key) :]: v for k, v in obj["loss_module"].items() if k.startswith(key)}
            counters = obj.get("state")
            if isinstance(counters, Mapping) and isinstance(counters.get("collected_frames"), int):
                step = counters["collected_frames"]
        elif isinstance(obj, Mapping) and any(
            _is_tensor_state_dict(obj.get(k)) for k in _NESTED_POLICY_KEYS
        ):
            key = next(k for k in _NESTED_POLICY_KEYS if _is_tensor_state_dict(obj.get(k)))
            state = obj[key]
            for step_key in ("step", "collected_frames"):
                if isinstance(obj.get(step_key), int):
                    step = obj[step_key]
                    break
        else:
            what = (
                f"dict with keys {sorted(map(str, obj))[:8]}"
                if isinstance(obj, Mapping)
                else type(obj).__name__
            )
            raise _Skip(
                f"not a policy state dict nor a trainer file (got a {what}); expected tensors by "
                "parameter "
                f"name, a `loss_module` entry, or one of {list(_NESTED_POLICY_KEYS)}"
            )
        try:
            policy.load_state_dict(state)
        except Exception as err:
            raise _Skip(
                f"state dict does not fit the policy built by `policy_factory` ({_short(err)})"
            ) from err
        return kind, key, step

    def _legacy_prefix(self, policy: nn.Module, loss_state: Mapping[str, Any]) -> str:
        wanted = list(policy.state_dict())
        keys = set(loss_state)
        if self.legacy_prefix is not None:
            prefixes = [self.legacy_prefix]
        else:
            prefixes = list(_LEGACY_PREFIXES)
            if wanted:
                first = wanted[0]
                prefixes += sorted(
                    k[: -len(first)] for k in keys if k.endswith(first) and k != first
                )
        for prefix in prefixes:
            if wanted and all(prefix + k in keys for k in wanted):
                return prefix
        tried = (
            repr(self.legacy_prefix)
            if self.legacy_prefix is not None
            else f"any of {list(_LEGACY_PREFIXES)}"
        )
        raise _Skip(
            f"trainer file has no policy weights under prefix {tried} matching the policy's keys "
            f"{wanted[:3]}; pass `legacy_prefix=`"
        )
