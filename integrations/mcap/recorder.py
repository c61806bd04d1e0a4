"""MCAP out: every online episode of a selection run, and its posterior, viewable in Foxglove.

:class:`McapRecorder` is a :class:`~torchrl_aops.workflow.recording.SelectionRecorder`:
pass it as `RolloutRunner(recorder=...)` or `select_checkpoints(recorder=...)`
(the CLI's `--record-mcap PATH`). It writes, all JSON with JSON schemas:

- `/aops/candidates/<id>`: one message per step `{episode, step, observation,
  action, reward}` of the candidate's episodes;
- `/aops/candidates/<id>/observation`: the observations `o_0 ... o_T` of each
  episode, the last one at the episode's end time;
- `/aops/candidates/<id>/episode`: markers `{"event": "start" | "end", "terminated"}`;
- `/aops/episodes`: one message per episode `{candidate, checkpoint, seed,
  return, discounted_return, length, terminated}` (also an MCAP metadata record);
- `/aops/posterior`: after every observation, each candidate's posterior
  mean, std and P(best);
- attachments added with :meth:`McapRecorder.attach` (`report.png`).

Step `k` of an episode is logged at `start + k * step_period`; episodes follow
each other in time. :meth:`McapRecorder.spec_for` gives the
:class:`McapSpec` that reads a candidate's episodes back as transitions.

The file is written as `<path>.partial` and renamed to `path` by
:meth:`McapRecorder.close`; each episode is flushed as its own chunk, so a
killed run leaves a `.partial` file readable up to its last episode
(`read_mcap(..., strict=False)` reads it).
"""

from __future__ import annotations

import json
import mimetypes
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from torchrl_aops.errors import ArgumentError, ClosedError
from torchrl_aops.workflow.files import check_output_file

from .spec import FieldSpec, McapSpec

__all__ = ["McapRecorder", "recorder_factory"]

_STEP_SCHEMA = {
    "type": "object",
    "title": "aops.Step",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "observation": {"type": "array", "items": {"type": "number"}},
        "action": {"type": "array", "items": {"type": "number"}},
        "reward": {"type": "number"},
    },
}
_OBS_SCHEMA = {
    "type": "object",
    "title": "aops.Observation",
    "properties": {
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "observation": {"type": "array", "items": {"type": "number"}},
    },
}
_MARKER_SCHEMA = {
    "type": "object",
    "title": "aops.EpisodeMarker",
    "properties": {
        "event": {"type": "string", "enum": ["start", "end"]},
        "terminated": {"type": "boolean"},
        "episode": {"type": "integer"},
        "seed": {"type": "integer"},
    },
}
_EPISODE_SCHEMA = {
    "type": "object",
    "title": "aops.Episode",
    "properties": {
        "episode": {"type": "integer"},
        "candidate": {"type": "string"},
        "checkpoint": {"type": ["string", "null"]},
        "seed": {"type": "integer"},
        "return": {"type": "number"},
        "discounted_return": {"type": "number"},
        "length": {"type": "integer"},
        "terminated": {"type": "boolean"},
    },
}
_POSTERIOR_SCHEMA = {
    "type": "object",
    "title": "aops.Posterior",
    "properties": {
        "num_observations": {"type": "integer"},
        "recommended": {"type": "string"},
        "candidates": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "name": {"type": "string"},
                    "mean": {"type": "number"},
                    "std": {"type": "number"},
                    "p_best": {"type": "number"},
                },
            },
        },
    },
}


def _flat(x: torch.Tensor) -> list[float]:
    return x.detach().to(torch.float64).reshape(-1).tolist()


class McapRecorder:
    """Write the episodes and posteriors of a selection run to an MCAP file.

    Args:
        path: the MCAP file to write (its directory is created).

    Keyword Args:
        step_period: seconds between two steps of an episode in the log.
        observation_key: where the trajectory holds observations.
        action_key: where it holds actions.
        reward_key: where it holds rewards.
        overwrite: replace an existing file at `path` (refused otherwise,
            before anything is written; a directory is always refused).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aops.workflow.rollouts import EpisodeResult
        >>> traj = TensorDict({"observation": torch.zeros(3, 2), "action": torch.ones(3, 1),
        ...     "next": {"observation": torch.ones(3, 2), "reward": torch.ones(3, 1)}}, [3])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with McapRecorder(f"{d}/run.mcap") as rec:
        ...         rec.add_candidate("pi", name="a", checkpoint="ckpt/a")
        ...         rec.record_episode(traj, EpisodeResult(2.71, 3.0, 3, 7, 0.1), policy="pi")
        ...     rec.episodes
        1
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        step_period: float = 0.02,
        observation_key: Any = "observation",
        action_key: Any = "action",
        reward_key: Any = ("next", "reward"),
        overwrite: bool = False,
    ) -> None:
        from mcap.writer import Writer

        if not (isinstance(step_period, (int, float)) and step_period > 0):
            raise ArgumentError(f"Expected `step_period` > 0 seconds, got {step_period!r}.")
        self.path = check_output_file(path, option="`path`", overwrite=overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.step_ns = int(round(step_period * 1e9))
        self.keys = (observation_key, action_key, reward_key)
        self._lock = threading.RLock()
        self._file = open(self.partial_path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="torchrl_aops")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._names: dict[int, tuple[str, str | None]] = {}
        self._clock = time.time_ns()
        self.episodes = 0
        self._closed = False

    # ------------------------------------------------------------- channels

    def _channel(self, topic: str, schema: dict) -> int:
        if topic not in self._channels:
            title = schema["title"]
            if title not in self._schemas:
                self._schemas[title] = self._writer.register_schema(
                    title, "jsonschema", json.dumps(schema).encode()
                )
            self._channels[topic] = self._writer.register_channel(
                topic, "json", self._schemas[title]
            )
        return self._channels[topic]

    def _write(self, topic: str, schema: dict, t: int, payload: dict) -> None:
        self._writer.add_message(self._channel(topic, schema), t, json.dumps(payload).encode(), t)

    @staticmethod
    def topic_of(name: str) -> str:
        """The step topic of candidate `name`."""
        return f"/aops/candidates/{name.strip('/')}"

    def spec_for(self, name: str) -> McapSpec:
        """The spec that reads candidate `name`'s episodes back as transitions."""
        return McapRecorder.spec_of(name)

    @staticmethod
    def spec_of(name: str, *, action_dtype: str = "float32") -> McapSpec:
        """The spec that reads candidate `name`'s recorded episodes back as transitions."""
        topic = McapRecorder.topic_of(name)
        return McapSpec(
            observation=FieldSpec(f"{topic}/observation", ("observation",)),
            action=FieldSpec(topic, ("action",), action_dtype),
            reward=FieldSpec(topic, ("reward",)),
            episodes=f"{topic}/episode",
        )

    # ------------------------------------------------------------------ API

    def add_candidate(self, policy: Any, *, name: str, checkpoint: str | None = None) -> None:
        """Name the candidate that `policy` stands for in the episodes it runs."""
        with self._lock:
            self._names[id(policy)] = (str(name), None if checkpoint is None else str(checkpoint))

    def record_episode(self, trajectory: Any, result: Any, *, policy: Any) -> None:
        """Write one episode (one chunk, flushed): steps, observations, markers, summary.

        Args:
            trajectory: the `(T,)` TensorDict of the episode (`env.rollout` layout).
            result: its `EpisodeResult` (returns, seed, truncated).
            policy: the policy that ran it (named by :meth:`add_candidate`).
        """
        obs_key, act_key, rew_key = self.keys
        obs = trajectory.get(obs_key).reshape(trajectory.shape[0], -1)
        nxt = trajectory.get(("next", obs_key) if isinstance(obs_key, str) else ("next", *obs_key))
        nxt = nxt.reshape(trajectory.shape[0], -1)
        act = trajectory.get(act_key).reshape(trajectory.shape[0], -1)
        rew = trajectory.get(rew_key).reshape(trajectory.shape[0], -1).sum(-1)
        with self._lock:
            self._check_open()
            name, checkpoint = self._names.get(id(policy), (f"policy-{id(policy):x}", None))
            topic = self.topic_of(name)
            ep = self.episodes
            start = max(self._clock, time.time_ns())
            terminated = not bool(getattr(result, "truncated", False))
            seed = int(result.seed)
            self._write(
                f"{topic}/episode",
                _MARKER_SCHEMA,
                start,
                {"event": "start", "episode": ep, "seed": seed},
            )
            obs_l, nxt_l, act_l, rew_l = obs.tolist(), nxt.tolist(), act.tolist(), rew.tolist()
            for k in range(len(act_l)):
                t = start + k * self.step_ns
                self._write(
                    f"{topic}/observation",
                    _OBS_SCHEMA,
                    t,
                    {"episode": ep, "step": k, "observation": obs_l[k]},
                )
                self._write(
                    topic,
                    _STEP_SCHEMA,
                    t,
                    {
                        "episode": ep,
                        "step": k,
                        "observation": obs_l[k],
                        "action": act_l[k],
                        "reward": rew_l[k],
                    },
                )
            end = start + len(act_l) * self.step_ns
            if act_l:
                self._write(
                    f"{topic}/observation",
                    _OBS_SCHEMA,
                    end,
                    {"episode": ep, "step": len(act_l), "observation": nxt_l[-1]},
                )
            self._write(
                f"{topic}/episode",
                _MARKER_SCHEMA,
                end,
                {"event": "end", "terminated": terminated, "episode": ep, "seed": seed},
            )
            summary = {
                "episode": ep,
                "candidate": name,
                "checkpoint": checkpoint,
                "seed": seed,
                "return": float(result.undiscounted_return),
                "discounted_return": float(result.discounted_return),
                "length": int(result.length),
                "terminated": terminated,
            }
            self._write("/aops/episodes", _EPISODE_SCHEMA, end, summary)
            self._writer.add_metadata(
                f"episode-{ep}", {k: "" if v is None else str(v) for k, v in summary.items()}
            )
            self._clock = end + self.step_ns
            self.episodes += 1
            self._flush()

    def record_posterior(
        self,
        *,
        names: Sequence[str],
        mean: Sequence[float],
        std: Sequence[float],
        probability_best: Sequence[float],
        num_observations: int,
    ) -> None:
        """Write the posterior of every candidate on `/aops/posterior` (flushed)."""
        mean, std, pb = (
            [float(v) for v in torch.as_tensor(x, dtype=torch.float64).reshape(-1).tolist()]
            for x in (mean, std, probability_best)
        )
        best = max(range(len(names)), key=lambda i: mean[i]) if names else 0
        with self._lock:
            self._check_open()
            t = max(self._clock, time.time_ns())
            self._write(
                "/aops/posterior",
                _POSTERIOR_SCHEMA,
                t,
                {
                    "num_observations": int(num_observations),
                    "recommended": str(names[best]) if names else "",
                    "candidates": [
                        {"name": str(n), "mean": m, "std": s, "p_best": p}
                        for n, m, s, p in zip(names, mean, std, pb, strict=True)
                    ],
                },
            )
            self._clock = t + 1
            self._flush()

    def attach(self, name: str, path: str | os.PathLike, media_type: str | None = None) -> None:
        """Attach a file to the recording (e.g. `report.png`)."""
        data = Path(path).read_bytes()
        media = media_type or mimetypes.guess_type(str(path))[0] or "application/octet-stream"
        with self._lock:
            self._check_open()
            t = time.time_ns()
            self._writer.add_attachment(t, max(self._clock, t), str(name), media, data)
            self._flush()

    def close(self) -> None:
        """Write the summary and rename `<path>.partial` to `path` (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()
            os.replace(self.partial_path, self.path)

    def abort(self) -> None:
        """Stop recording and delete `<path>.partial` (a run that failed before it began)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._file.close()
            self.partial_path.unlink(missing_ok=True)

    def _flush(self) -> None:
        self._writer.flush()  # closes the chunk in progress
        os.fsync(self._file.fileno())

    def _check_open(self) -> None:
        if self._closed:
            raise ClosedError(f"The recorder of {str(self.path)!r} is closed.")

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recorder_factory(path: str | os.PathLike, *, overwrite: bool = False) -> McapRecorder:
    """Entry point `torchrl_aops.recorders: mcap` (the CLI's `--record-mcap PATH`)."""
    return McapRecorder(path, overwrite=overwrite)
