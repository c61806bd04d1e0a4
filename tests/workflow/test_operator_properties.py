"""Property tests of the operator verbs (issue 26): whatever the input, a refused call
changes no byte of the run directory, and `status` still works after it.

Returns, seeds, ids and `n` are drawn by hypothesis over the values an operator (or a
hostile tester) could type; the state is a real store of 4 candidates.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_aops.workflow import operator
from torchrl_aops.workflow.state.store import SelectionStore

torch.set_num_threads(1)
IDS = ["a", "b", "c", "d"]
REFUSED = (ValueError, TypeError, KeyError)
SETTINGS = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,  # the same examples every run: a failure reproduces
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture
def out(tmp_path) -> Path:
    d = torch.tensor([[abs(i - j) / 3.0 for j in range(4)] for i in range(4)])
    with SelectionStore(tmp_path / "state.db", config={"seed": 0, "budget": 0}) as s:
        s.add_candidates([{"id": c, "ope": float(i)} for i, c in enumerate(IDS)])
        s.set_distances(d)
    operator.suggest(tmp_path, 2)  # two pending slots (seeds 0 and 1)
    operator.observe(tmp_path, "a", -1.0, unplanned=True, observation_id="first")
    return tmp_path


def _bytes(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.iterdir())}


def _check(out: Path, call) -> None:
    """Run `call`; if it is refused, no byte changed. Either way `status` works."""
    before = _bytes(out)
    try:
        call()
    except REFUSED:
        assert _bytes(out) == before
    st_ = operator.status(out)
    assert st_.recommended in IDS and math.isfinite(st_.posterior_mean)


returns = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e100, 1e101, -1e308, 1e308, 5e-324, -0.0]),
    st.text(max_size=6),
    st.sampled_from(["1e308", "nan", "-inf", "-141.7", "0x10", " 3 "]),
    st.booleans(),
    st.none(),
)
seeds = st.one_of(st.none(), st.integers(-3, 8), st.sampled_from([2**63, True]))
ids = st.one_of(st.none(), st.text(max_size=8), st.sampled_from(["first", "episode-0"]))
candidates = st.one_of(st.sampled_from([*IDS, "", "nope", "../a"]), st.text(max_size=4))


@SETTINGS
@given(candidate=candidates, value=returns, seed=seeds, oid=ids, unplanned=st.booleans())
def test_observe(out, candidate, value, seed, oid, unplanned):
    _check(
        out,
        lambda: operator.observe(
            out, candidate, value, seed=seed, observation_id=oid, unplanned=unplanned
        ),
    )


@SETTINGS
@given(n=st.one_of(st.integers(-3, 3), st.sampled_from([1001, 100_000, True, 2.0, "2"])))
def test_suggest(out, n):
    _check(out, lambda: operator.suggest(out, n))


@SETTINGS
@given(oid=st.one_of(st.text(max_size=8), st.sampled_from(["first", "", "episode-0"])))
def test_retract(out, oid):
    _check(out, lambda: operator.retract(out, oid))


@SETTINGS
@given(
    slots=st.lists(st.one_of(st.integers(-2, 6), st.sampled_from([True, 1.5])), max_size=3),
    every=st.booleans(),
)
def test_release(out, slots, every):
    _check(out, lambda: operator.release(out, slots, all_unreported=every))
