"""Alignment on the control clock: one file's collected messages as transition arrays.

Private helpers of :mod:`torchrl_aops.integrations.mcap.reader` (its module docstring
gives the rules): the fields of each role as a matrix in time order, the episodes from
their markers, and per control step the observation, the next one and the reward.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ._roles import _FileData, _Role
from .errors import (
    EmptyEpisodeError,
    FieldMismatchError,
    McapError,
    StaleObservationError,
    TopicMissingError,
)
from .spec import FieldSpec, McapSpec


def _np_dtype(name: str) -> np.dtype:
    return np.dtype({"bool": "bool"}.get(name, name))


def _column(role: _Role, i: int, dtype: str, path: Path, order: np.ndarray) -> np.ndarray:
    name = role.getters[i][0]
    raw = role.values[i]
    try:
        arr = np.asarray(raw, dtype=_np_dtype(dtype))
    except (ValueError, TypeError):
        arr = None
    if arr is None or arr.dtype == object:
        first = np.shape(raw[0]) if raw else ()
        for j, value in enumerate(raw):
            try:
                ok = np.shape(value) == first and np.asarray(value, dtype=np.float64) is not None
            except (ValueError, TypeError):
                ok = False
            if not ok:
                raise FieldMismatchError(
                    f"expected field {name!r} ({role.name}) to be numeric with shape {first} as "
                    f"in the first message, got {value!r}.",
                    path=path,
                    topic=role.topic,
                    log_time=role.times[j],
                )
        raise FieldMismatchError(  # pragma: no cover - numpy accepted each value alone
            f"expected field {name!r} ({role.name}) to be numeric.", path=path, topic=role.topic
        )
    arr = arr.reshape(len(raw), -1)
    return arr[order]


def _matrix(role: _Role, fs: FieldSpec, path: Path) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(role.times, dtype=np.int64)
    order = np.argsort(times, kind="stable")
    cols = [_column(role, i, fs.dtype, path, order) for i in range(len(role.getters))]
    return times[order], (np.concatenate(cols, axis=1) if len(cols) > 1 else cols[0])


def _episodes(data: _FileData, spec: McapSpec) -> list[tuple[int | None, int | None, bool]]:
    """`(start, end, terminated)` per episode; `None` = open on that side."""
    if spec.episodes is None:
        return [(None, None, False)]
    role = data.roles["episodes"]
    times = np.asarray(role.times, dtype=np.int64)
    order = np.argsort(times, kind="stable")
    events, terms = role.values
    out: list[tuple[int | None, int | None, bool]] = []
    start: int | None = None
    is_open = False
    for j in order:
        t, event = int(times[j]), events[j]
        if event == "start":
            if is_open:
                out.append((start, t, False))  # cut by a new start: truncated
            start, is_open = t, True
        elif event == "end":
            out.append((start if is_open else start, t, bool(terms[j])))
            start, is_open = t, False
        else:
            raise FieldMismatchError(
                f"expected episode marker field {spec.event_field!r} to be 'start' or 'end', got "
                f"{event!r}.",
                path=data.path,
                topic=spec.episodes,
                log_time=t,
            )
    if is_open:
        out.append((start, None, False))
    return out


def _align(data: _FileData, spec: McapSpec, reward_fn: Callable | None) -> dict[str, np.ndarray]:
    path = data.path
    obs_t, obs = _matrix(data.roles["observation"], spec.observation, path)
    act_t, act = _matrix(data.roles["action"], spec.action, path)
    if "clock" in data.roles:
        clock_t = np.sort(np.asarray(data.roles["clock"].times, dtype=np.int64), kind="stable")
        a_idx = np.searchsorted(act_t, clock_t, side="right") - 1
        if (a_idx < 0).any():
            bad = int(clock_t[int(np.argmax(a_idx < 0))])
            raise StaleObservationError(
                "no action at or before this control step of the clock topic.",
                path=path,
                topic=spec.action.topic,
                log_time=bad,
            )
        act_t, act = clock_t, act[a_idx]
    if spec.reward is not None:
        rew_t, rew = _matrix(data.roles["reward"], spec.reward, path)
        if rew.shape[1] != 1:
            raise FieldMismatchError(
                f"expected a scalar reward field, got {rew.shape[1]} values per message.",
                path=path,
                topic=spec.reward.topic,
                log_time=int(rew_t[0]),
            )
        cum = np.concatenate([[0.0], np.cumsum(rew[:, 0].astype(np.float64))])
    max_age = None if spec.max_age is None else int(round(spec.max_age * 1e9))
    parts: dict[str, list[np.ndarray]] = defaultdict(list)
    for start, end, terminated in _episodes(data, spec):
        lo = 0 if start is None else int(np.searchsorted(act_t, start, side="left"))
        hi = len(act_t) if end is None else int(np.searchsorted(act_t, end, side="left"))
        if hi <= lo:
            raise EmptyEpisodeError(
                f"the episode from log_time {start} to {end} holds no action on the action "
                "topic; drop its markers or check the topics of the spec.",
                path=path,
                topic=spec.clock_topic,
                log_time=start if start is not None else end,
            )
        t = act_t[lo:hi]
        i = np.searchsorted(obs_t, t, side="right") - 1
        _check_age(obs_t, i, t, max_age, path, spec.observation.topic)
        t_end = t[-1] if end is None else end
        t_next = np.concatenate([t[1:], [t_end if end is not None else np.iinfo(np.int64).max]])
        i_next = np.searchsorted(obs_t, t_next, side="right") - 1
        if end is not None:
            _check_age(obs_t, i_next[-1:], t_next[-1:], max_age, path, spec.observation.topic)
        n = hi - lo
        if spec.reward is not None:
            r_lo = np.searchsorted(rew_t, t, side="left")
            r_hi = np.searchsorted(rew_t, t_next, side="left")
            if end is not None:
                r_hi[-1] = np.searchsorted(rew_t, end, side="right")
            parts["reward"].append((cum[r_hi] - cum[r_lo]).astype(np.float32))
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        term[-1] = terminated
        trunc[-1] = not terminated
        init = np.zeros(n, dtype=bool)
        init[0] = True
        parts["observation"].append(obs[i])
        parts["next_observation"].append(obs[i_next])
        parts["action"].append(act[lo:hi])
        parts["terminated"].append(term)
        parts["truncated"].append(trunc)
        parts["is_init"].append(init)
        parts["step_count"].append(np.arange(n, dtype=np.int64))
        parts["log_time"].append(t.astype(np.int64))
        parts["episode_len"].append(np.array([n]))
    out = {k: np.concatenate(v) for k, v in parts.items()}
    if spec.reward is None:
        if reward_fn is None:
            raise McapError(
                "the spec has no [reward] table and no `reward_fn` was given; add one of them."
            )
        with torch.no_grad():
            r = reward_fn(
                torch.from_numpy(out["observation"]).float(),
                torch.from_numpy(out["action"]),
                torch.from_numpy(out["next_observation"]).float(),
            )
        r = torch.as_tensor(r).reshape(-1)
        if r.numel() != len(out["action"]):
            raise McapError(
                f"expected `reward_fn` to return one reward per step ({len(out['action'])}), got "
                f"{r.numel()} values.",
                path=path,
            )
        out["reward"] = r.to(torch.float32).numpy()
    if not np.isfinite(out["reward"]).all():
        j = int(np.argmax(~np.isfinite(out["reward"])))
        raise FieldMismatchError(
            "expected finite rewards, got nan or inf.",
            path=path,
            topic=None if spec.reward is None else spec.reward.topic,
            log_time=int(out["log_time"][j]),
        )
    return out


def _check_age(obs_t, i, t, max_age, path, topic) -> None:
    if (i < 0).any():
        j = int(np.argmax(i < 0))
        raise StaleObservationError(
            "no observation at or before this action; the observation topic starts later. "
            "Trim the log or start the episode after the first observation.",
            path=path,
            topic=topic,
            log_time=int(t[j]),
        )
    if max_age is not None:
        age = t - obs_t[i]
        if (age > max_age).any():
            j = int(np.argmax(age > max_age))
            raise StaleObservationError(
                f"the latest observation before this step is {age[j] / 1e9:.6g} s old, more than "
                f"max_age {max_age / 1e9:g} s (observation at log_time {int(obs_t[i[j]])}).",
                path=path,
                topic=topic,
                log_time=int(t[j]),
            )


def _check_topics(data: _FileData, spec: McapSpec) -> None:
    for role in data.roles.values():
        if not role.times:
            counts = ", ".join(f"{t} ({n})" for t, n in sorted(data.topic_counts.items()))
            raise TopicMissingError(
                f"expected messages on topic {role.topic!r} ({role.name}); the file has: "
                f"{counts or 'no messages'}.",
                path=data.path,
                topic=role.topic,
                topics=data.topic_counts,
            )
