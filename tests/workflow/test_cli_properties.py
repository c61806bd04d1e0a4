"""Property tests of the command line (issue 34): random flag values, random damage to OUT.

Whatever a hostile user types into a numeric flag of `select`, and whatever happens to a
file of the run directory before `status`, `report`, `suggest`, `observe` or
`select --resume`: a refusal is exit 2 with one line naming the flag or a file, a
refused command changes no byte of OUT, and nothing is exit 3 (a bug).

The run is a real one (3 tiny CartPole candidates, 2 returns); each example works on a
copy. Hypothesis draws the values, derandomised so that a failure reproduces.
"""

from __future__ import annotations

import shutil
import tempfile
import warnings
from pathlib import Path

import pytest
import torch
from aops_helpers import (
    TINY_FQE,
    cartpole_cli,
    dir_bytes,
    write_checkpoints,
    write_dataset,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from torchrl_aops.workflow.cli import EXIT_DATA, app
from torchrl_aops.workflow.state.store import read_state

torch.set_num_threads(1)
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
ACCEPTED = (0, 1, 4)  # ok, --fail-below's gate, nothing clears --must-beat


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli-properties")
    write_checkpoints(root / "ckpt", num=3)
    write_dataset(root / "data", frames=300)
    res = CliRunner().invoke(app, cartpole_cli(root, root / "out", 2, fqe=TINY_FQE))
    assert res.exit_code == 0, res.output
    return root


def _copy(run: Path) -> Path:
    dest = Path(tempfile.mkdtemp(dir=run)) / "out"
    shutil.copytree(run / "out", dest)
    return dest


def _check(out: Path, args: list[str], names: tuple[str, ...]) -> int:
    """Run the CLI; a refusal is exit 2 naming one of `names` and leaves OUT as it was."""
    before = dir_bytes(out, locks=False)
    with warnings.catch_warnings():  # a damaged cache is a warning (it is rebuilt), not an error
        warnings.simplefilter("ignore")
        res = CliRunner().invoke(app, args)
    assert res.exit_code in (*ACCEPTED, EXIT_DATA), (args, res.exit_code, res.output)
    if res.exit_code == EXIT_DATA:
        assert any(n in res.stderr for n in names), (args, res.stderr)
        assert "Traceback" not in res.stderr
        assert dir_bytes(out, locks=False) == before, args
    return res.exit_code


numbers = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(["", "1e400", "-0", "0x10", "abc", "1,2"]),
)
NUMERIC_FLAGS = [
    "--gamma", "--seed", "--num-states", "--max-steps", "--workers", "--stop-when-confident",
    "--tolerance", "--confidence", "--must-beat", "--fail-below", "--top", "--budget",
]  # fmt: skip


@SETTINGS
@given(flag=st.sampled_from(NUMERIC_FLAGS), value=numbers)
def test_any_value_of_a_numeric_flag_is_taken_or_refused_naming_it(run, flag, value):
    out = _copy(run)
    if flag == "--budget" and isinstance(value, int) and value > 2:
        value = 2  # more would run episodes: the refusals are what this test is about
    args = cartpole_cli(run, out, 2, fqe=TINY_FQE, extra=("--resume", flag, str(value)))
    _check(out, args, (flag,))


@SETTINGS
@given(bounds=st.one_of(st.text(max_size=8), st.tuples(numbers, numbers).map(
    lambda b: f"{b[0]},{b[1]}")))  # fmt: skip
def test_any_return_bounds_are_taken_or_refused_naming_the_flag(run, bounds):
    out = _copy(run)
    extra = ("--resume", "--stop-rule", "anytime", "--return-bounds", bounds)
    _check(out, cartpole_cli(run, out, 2, fqe=TINY_FQE, extra=extra), ("--return-bounds",))


DAMAGE = ("truncate", "garbage", "flip", "delete", "empty")


def _damage(path: Path, how: str, at: float) -> None:
    data = path.read_bytes()
    cut = int(len(data) * at)
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        path.write_bytes(data[:cut])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "garbage":
        path.write_bytes(bytes((7 * i + 13) % 256 for i in range(max(16, cut))))
    else:  # flip one byte
        i = min(cut, len(data) - 1)
        path.write_bytes(data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1 :])


@SETTINGS
@given(
    index=st.integers(min_value=0, max_value=50),
    how=st.sampled_from(DAMAGE),
    at=st.floats(min_value=0.0, max_value=1.0),
    command=st.sampled_from(["status", "report", "suggest", "observe", "resume"]),
)
def test_damage_to_any_file_of_out_is_never_a_bug_and_a_refusal_names_a_file(
    run, index, how, at, command
):
    out = _copy(run)
    files = sorted(p for p in out.rglob("*") if p.is_file() and not p.name.endswith(".lock"))
    target = files[index % len(files)]
    cid = read_state(run / "out" / "state.db")["candidates"][0]["id"]
    _damage(target, how, at)
    args = {
        "status": ["status", str(out)],
        "report": ["report", str(out)],
        "suggest": ["suggest", str(out), "--n", "1"],
        "observe": ["observe", str(out), cid, "1.5", "--unplanned"],
        "resume": cartpole_cli(run, out, 2, fqe=TINY_FQE, extra=("--resume",)),
    }[command]
    _check(out, args, (str(out), target.name, "--budget"))
