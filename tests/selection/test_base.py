"""The `PolicyModel` protocol: what the selector needs of a model."""

from __future__ import annotations

import pytest
import torch
from conftest import random_problem

from torchrl_aops.selection.models.base import PolicyModel
from torchrl_aops.selection.models.gp import PolicyGP
from torchrl_aops.selection.models.independent import IndependentModel
from torchrl_aops.selection.observations import PolicyObservations


@pytest.mark.parametrize(
    "make", [lambda d: PolicyGP(d, num_ope_sources=1), lambda d: IndependentModel()]
)
def test_models_implement_the_protocol(make):
    d, ope, returns = random_problem(5, 0)
    model = make(d)
    assert isinstance(model, PolicyModel)
    obs = PolicyObservations.empty(5, ope=ope)
    for k, v in returns:
        obs.add_return(k, v)
    model.fit(obs, max_iter=20, warm_start=False)
    post = model.posterior(obs)
    assert post.mean.shape == (5,) and bool(torch.isfinite(post.variance).all())
    state = {n: t.clone() for n, t in model.state_dict().items()}
    model.load_state_dict(state)
    assert isinstance(model.hyperparameters(), dict)


def test_selector_has_no_model_type_branches():
    import inspect

    from torchrl_aops.selection import selector

    assert "isinstance(self._model" not in inspect.getsource(selector)
    assert not hasattr(selector.ActivePolicySelector, "summary")
