"""Random sequences of valid and invalid selector calls (Hypothesis).

Every refused call leaves `state_dict()` identical; after every accepted one
the posterior is finite. Distances and values come at scales from 1e-300 to
1e300 (values up to the representable 1e100), mixed with nan, inf and
unrepresentable inputs.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import random_problem
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_selector import _assert_same_state

from torchrl_aops import ActivePolicySelector

BAD = [math.nan, math.inf, -math.inf, 1e200, -1e101]
values = st.one_of(st.floats(-50.0, 50.0), st.sampled_from(BAD))
policies = st.one_of(st.integers(-1, 5), st.sampled_from(["0", "2", "p3", "nope"]))


def _corrupt(state, how):
    state = copy.deepcopy(state)
    if how == "index":
        if state["history"]["policy"].numel():
            state["history"]["policy"][0] = len(state["names"]) + 3
        else:
            state["names"] = state["names"][:-1]
    elif how == "nan":
        state["ope"][0, 0] = math.inf
        if state["history"]["value"].numel():
            state["history"]["value"][-1] = math.nan
    elif how == "names":
        state["names"] = state["names"] + ["extra"]
    elif how == "missing":
        del state["model"]
    return state


actions = st.one_of(
    st.tuples(st.just("observe"), policies, values),
    st.tuples(st.just("observe_many"), st.lists(st.tuples(policies, values), max_size=3)),
    st.tuples(
        st.just("add_policy"),
        st.lists(st.one_of(st.floats(0.0, 3.0), st.sampled_from([math.nan, -1.0])), max_size=5),
        st.one_of(st.none(), st.floats(-20.0, 20.0), st.sampled_from([math.inf, 1e160])),
        st.one_of(st.none(), st.floats(0.0, 3.0), st.sampled_from([math.inf, -1.0])),
    ),
    st.tuples(st.just("load"), st.sampled_from([None, "index", "nan", "names", "missing"])),
    st.tuples(st.just("suggest"), st.sampled_from([None, 2, 0, -1])),
    st.tuples(st.just("probability_best"), st.sampled_from([16, 0, -3])),
)


@settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    distance_scale=st.sampled_from([1e-300, 1e-3, 1.0, 1e3, 1e300]),
    value_scale=st.sampled_from([1e-6, 1.0, 1e90]),
    model=st.sampled_from(["gp", "independent"]),
    calls=st.lists(actions, min_size=1, max_size=6),
)
def test_refused_calls_change_nothing_and_accepted_calls_keep_the_posterior_finite(
    distance_scale, value_scale, model, calls
):
    d, ope, _ = random_problem(3, 0)
    sel = ActivePolicySelector(
        d * distance_scale,
        ope=ope[0] * value_scale,
        ope_stderr=torch.ones(3, dtype=torch.float64) * value_scale,
        model=model,
        seed=0,
    )
    saved = copy.deepcopy(sel.state_dict())
    for call in calls:
        name = call[0]
        before = copy.deepcopy(sel.state_dict())
        try:
            if name == "observe":
                sel.observe(call[1], call[2] * value_scale)
            elif name == "observe_many":
                sel.observe_many([p for p, _ in call[1]], [v * value_scale for _, v in call[1]])
            elif name == "add_policy":
                row = torch.tensor(call[1], dtype=torch.float64) * distance_scale
                ope_k = None if call[2] is None else [call[2] * value_scale]
                err_k = None if call[3] is None else [call[3] * value_scale]
                sel.add_policy(row, ope=ope_k, ope_stderr=err_k, name=f"p{sel.num_policies}")
            elif name == "load":
                sel.load_state_dict(saved if call[1] is None else _corrupt(saved, call[1]))
            elif name == "suggest":
                sel.suggest(call[1])
            else:
                sel.probability_best(call[1])
        except (ValueError, TypeError):
            _assert_same_state(sel.state_dict(), before)
            continue
        mean, std = sel.posterior()
        assert bool(torch.isfinite(mean).all()), (name, mean)
        assert bool(torch.isfinite(std).all()), (name, std)
        saved = copy.deepcopy(sel.state_dict())


def test_the_property_test_sees_refusals():
    """The invalid calls above really are refused (so the property is not vacuous)."""
    d, ope, _ = random_problem(3, 0)
    sel = ActivePolicySelector(d, ope=ope[0], ope_stderr=torch.ones(3))
    for bad in BAD:
        with pytest.raises(ValueError):
            sel.observe(0, bad)
    with pytest.raises(ValueError):
        sel.probability_best(0)
    with pytest.raises(ValueError):
        sel.add_policy(torch.ones(3), ope=[1.0], ope_stderr=[math.inf])
    with pytest.raises(ValueError):
        sel.load_state_dict(_corrupt(sel.state_dict(), "names"))
