"""MCAP fixtures written with the real `mcap` writer: two episodes, 50 Hz state, 10 Hz commands."""

from __future__ import annotations

import json
from pathlib import Path

MS = 1_000_000  # ns

SPEC = {
    "observation": {"topic": "/robot/state", "field": "position"},
    "action": {"topic": "/robot/command", "field": "effort"},
    "reward": {"topic": "/rl/reward", "field": "value"},
    "episodes": {"topic": "/rl/episode"},
    "max_age": 0.05,
}

SPEC_TOML = """
[observation]
topic = "/robot/state"
field = "position"        # dotted path into the decoded message
[action]
topic = "/robot/command"
field = "effort"
[reward]
topic = "/rl/reward"
field = "value"
[episodes]
topic = "/rl/episode"
"""

# Exact transitions of `write_fixture` (episode 1 terminated, episode 2 truncated).
EXPECTED = {
    "observation": [
        [0.0, -0.0],
        [0.1, -0.1],
        [0.2, -0.2],
        [0.3, -0.3],
        [1.0, -1.0],
        [1.1, -1.1],
        [1.2, -1.2],
    ],
    "next_observation": [
        [0.1, -0.1],
        [0.2, -0.2],
        [0.3, -0.3],
        [0.4, -0.4],
        [1.1, -1.1],
        [1.2, -1.2],
        [1.3, -1.3],
    ],
    "action": [[0.0], [1.0], [2.0], [3.0], [4.0], [5.0], [6.0]],
    "reward": [1.0, 1.5, 1.0, 3.0, 1.0, 1.0, 1.0],
    "terminated": [False, False, False, True, False, False, False],
    "truncated": [False, False, False, False, False, False, True],
    "is_init": [True, False, False, False, True, False, False],
    "log_time": [10 * MS, 110 * MS, 210 * MS, 310 * MS, 1010 * MS, 1110 * MS, 1210 * MS],
}


def write_fixture(
    path: Path, *, chunk_size: int = 1024 * 1024, empty_episode: bool = False, finish: bool = True
) -> Path:
    """Write the two-episode log; returns `path`."""
    from mcap.writer import Writer

    messages = []  # (t_ns, topic, payload)
    for k in range(71):  # robot state at 50 Hz, 0 .. 1400 ms
        t = 20 * k
        messages.append((t * MS, "/robot/state", {"position": [t / 1000, -t / 1000], "v": k}))
        messages.append((t * MS + 1, "/camera/info", {"width": 640}))  # unrelated topic
        messages.append((t * MS + 2, "/diagnostics", {"ok": True}))  # channel without schema
    for i, t in enumerate([10, 110, 210, 310, 1010, 1110, 1210]):  # commands at 10 Hz
        messages.append((t * MS, "/robot/command", {"effort": float(i)}))
        messages.append((t * MS, "/rl/reward", {"value": 1.0}))  # stamped with its action
    messages.append((150 * MS, "/rl/reward", {"value": 0.5}))  # inside step 1
    messages.append((400 * MS, "/rl/reward", {"value": 2.0}))  # with the end marker: last step
    messages.append((0, "/rl/episode", {"event": "start"}))
    messages.append((400 * MS, "/rl/episode", {"event": "end", "terminated": True}))
    messages.append((1000 * MS, "/rl/episode", {"event": "start"}))
    messages.append((1300 * MS, "/rl/episode", {"event": "end", "terminated": False}))
    if empty_episode:
        messages.append((500 * MS, "/rl/episode", {"event": "start"}))
        messages.append((600 * MS, "/rl/episode", {"event": "end", "terminated": True}))
    messages.sort(key=lambda m: m[0])
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start()
        schema = w.register_schema("Generic", "jsonschema", b'{"type": "object"}')
        channels = {}
        for topic in ("/robot/state", "/camera/info", "/robot/command", "/rl/episode"):
            channels[topic] = w.register_channel(topic, "json", schema)
        for topic in ("/diagnostics", "/rl/reward"):  # no schema
            channels[topic] = w.register_channel(topic, "json", 0)
        for t, topic, payload in messages:
            w.add_message(channels[topic], t, json.dumps(payload).encode(), t)
        if finish:
            w.finish()
    return path
