"""The MCAP throughput benchmark runs, reads every transition and prints its rates."""

from __future__ import annotations

from conftest import load_benchmark


def test_tiny_run_reads_every_step(capsys):
    out = load_benchmark("mcap_throughput").main(["--messages", "2400", "--repeats", "1"])
    assert out["messages"] == 2400 + 4  # 200 steps of 12 messages, two episodes' markers
    assert out["transitions"] == 200
    assert out["read_transitions_msgs_per_s"] > 0 and out["raw_library_msgs_per_s"] > 0
    assert "x the raw library" in capsys.readouterr().out
