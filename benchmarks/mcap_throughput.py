"""MCAP in: messages per second decoded and aligned into transitions, on one core.

Writes a synthetic robot log (state at 50 Hz with 7 joint positions, commands
at 10 Hz, rewards, episode markers and an unrelated camera-info topic), then
times, best of `--repeats`:

- the raw `mcap` library decoding every message (`iter_decoded_messages` with a
  JSON decoder): the bound this reader is held against;
- :func:`torchrl_aops.integrations.mcap.read_transitions`: every message of
  the file read, the spec's topics decoded, then aligned into transitions.

Run from the repository root::

    python benchmarks/mcap_throughput.py                   # 200k messages
    python benchmarks/mcap_throughput.py --messages 20000  # quick

Target: at least 50k messages/s decoded and aligned (the library: ~95k/s).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from torchrl_aops.integrations.mcap import McapSpec, read_transitions

SPEC = McapSpec.from_dict(
    {
        "observation": {"topic": "/robot/state", "field": ["position", "velocity"]},
        "action": {"topic": "/robot/command", "field": "effort"},
        "reward": {"topic": "/rl/reward", "field": "value"},
        "episodes": {"topic": "/rl/episode"},
        "max_age": 0.05,
    }
)


def write_log(path: Path, num_messages: int, *, episode_seconds: float = 10.0) -> int:
    """A log of about `num_messages` messages; returns the exact count."""
    from mcap.writer import Writer

    ms = 1_000_000
    count = 0
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("Generic", "jsonschema", b'{"type": "object"}')
        ch = {
            t: w.register_channel(t, "json", schema)
            for t in ("/robot/state", "/robot/command", "/rl/reward", "/rl/episode", "/camera/info")
        }
        # per 100 ms: 5 states, 5 camera infos, 1 command, 1 reward
        steps = max(1, num_messages // 12)
        per_episode = int(episode_seconds * 10)
        for k in range(steps):
            t0 = k * 100 * ms
            if k % per_episode == 0:
                w.add_message(ch["/rl/episode"], t0, b'{"event": "start"}', t0)
                count += 1
            for j in range(5):
                t = t0 + j * 20 * ms
                x = [0.001 * (k * 5 + j + i) for i in range(7)]
                state = {"position": x, "velocity": x[::-1], "seq": k * 5 + j}
                w.add_message(ch["/robot/state"], t, json.dumps(state).encode(), t)
                w.add_message(ch["/camera/info"], t + 1, b'{"width": 640, "height": 480}', t + 1)
            t = t0 + 5 * ms
            w.add_message(
                ch["/robot/command"], t, json.dumps({"effort": [0.1, -0.2, 0.3]}).encode(), t
            )
            w.add_message(ch["/rl/reward"], t, b'{"value": 1.0}', t)
            count += 12
            if k % per_episode == per_episode - 1 or k == steps - 1:
                t = t0 + 99 * ms
                w.add_message(ch["/rl/episode"], t, b'{"event": "end", "terminated": false}', t)
                count += 1
        w.finish()
    return count


def raw_library(path: Path) -> int:
    from mcap.decoder import DecoderFactory
    from mcap.reader import make_reader

    class JsonFactory(DecoderFactory):
        def decoder_for(self, encoding, schema):
            return json.loads if encoding == "json" else None

    n = 0
    with path.open("rb") as f:
        for _ in make_reader(f, decoder_factories=[JsonFactory()]).iter_decoded_messages():
            n += 1
    return n


def best_of(fn, repeats: int) -> tuple[float, float]:
    """Best wall-clock and best CPU seconds of `repeats` calls (CPU time is what one core
    spent, also on a machine shared with other jobs)."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=200_000, help="messages in the log")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs; the best is kept")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "log.mcap"
        n = write_log(path, args.messages)
        size = path.stat().st_size
        assert raw_library(path) == n
        t_raw, c_raw = best_of(lambda: raw_library(path), args.repeats)
        td = read_transitions(path, SPEC)
        t_ours, c_ours = best_of(lambda: read_transitions(path, SPEC), args.repeats)
    decoded = n - n * 5 // 12  # the camera topic is skipped, not decoded
    out = {
        "messages": n,
        "transitions": int(td.shape[0]),
        "raw_library_msgs_per_s": n / t_raw,
        "read_transitions_msgs_per_s": n / t_ours,
        "read_transitions_decoded_msgs_per_s": decoded / t_ours,
        "raw_library_msgs_per_cpu_s": n / c_raw,
        "read_transitions_msgs_per_cpu_s": n / c_ours,
        "read_transitions_decoded_msgs_per_cpu_s": decoded / c_ours,
    }
    print(f"log: {n} messages ({size / 2**20:.1f} MiB), {out['transitions']} transitions")
    for unit, suffix in (("wall s", "per_s"), ("CPU s", "per_cpu_s")):
        raw, ours = out[f"raw_library_msgs_{suffix}"], out[f"read_transitions_msgs_{suffix}"]
        dec = out[f"read_transitions_decoded_msgs_{suffix}"]
        print(f"raw mcap library, every message decoded : {raw:>9.0f} msg / {unit}")
        print(
            f"read_transitions, messages of the file  : {ours:>9.0f} msg / {unit}  ({dec:.0f} "
            f"decoded; target >= 50000); {ours / raw:.2f}x the raw library"
        )
    return out


if __name__ == "__main__":
    main()
