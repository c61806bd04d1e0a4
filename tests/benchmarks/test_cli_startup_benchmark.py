"""The start-up benchmark's pieces: its table, and the processes it times (one thread, the
measured checkout first on the path). The timing itself is the benchmark's, not a test's."""

from __future__ import annotations

import doctest
import os
import sys
from pathlib import Path

from conftest import load_benchmark


def test_the_table_shows_every_repeat_the_max_and_the_limit():
    bench = load_benchmark("cli_startup")
    assert doctest.testmod(bench).failed == 0
    text = bench.table({"status": [1.25, 0.75, 2.5], "release": []})
    assert text.splitlines()[2] == "| `status` | 1.25 0.75 2.50 | **2.50** | 1.25 | 1 |"
    assert "release" not in text  # a command that was not timed has no row


def test_each_timed_process_runs_the_measured_checkout_on_one_thread(tmp_path):
    bench = load_benchmark("cli_startup")
    timer = bench.Timer(tmp_path)
    assert timer.env["PYTHONPATH"].split(os.pathsep)[0] == str(tmp_path)
    assert timer.env["OMP_NUM_THREADS"] == timer.env["OPENBLAS_NUM_THREADS"] == "1"
    seconds, out = timer.run([sys.executable, "-c", "import os; print(os.getcwd())"])
    assert seconds > 0 and Path(out.strip()) == tmp_path
    command = bench.cli_command()
    assert Path(command[0]).is_file() and (len(command) == 1 or command[1:] == ["-m",
                                           "torchrl_aops.workflow.cli"])  # fmt: skip
