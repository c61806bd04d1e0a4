"""`SelectorConfig`: each field checked once, keyword and config calls alike, a pure model maker."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch

from torchrl_aops import ActivePolicySelector, GPPriors, SelectorConfig
from torchrl_aops.selection import acquisition as acq
from torchrl_aops.selection.config import make_acquisition, make_model
from torchrl_aops.selection.models.gp import PolicyGP
from torchrl_aops.selection.models.kernels import scaled_distance_kernel
from torchrl_aops.selection.models.trust import TrustPriors

DATA = Path(__file__).parent / "data"

# One bad value per field, the error and what it must say (the field's name, what it got).
BAD = {
    "model": ("forest", ValueError, r"Expected `model` in \('gp', 'independent'\), got 'forest'"),
    "acquisition": ("greedy", ValueError, r"Expected `acquisition` in .*got 'greedy'"),
    "seed": (1.5, TypeError, r"Expected `seed` to be an int, got 1.5"),
    "kernel": ("cosine", ValueError, r"Expected `kernel` in \[.*'rbf'\], got 'cosine'"),
    "noise": ("loud", ValueError, r"Expected `noise` in .*got 'loud'"),
    "variance_bandwidth": (-0.5, ValueError, r"Expected a positive `variance_bandwidth`, got -0.5"),
    "tie_noise": (1, TypeError, r"Expected `tie_noise` to be a bool, got 1"),
    "sqrt_beta": (-1.0, ValueError, r"Expected a finite `sqrt_beta` >= 0.0, got -1.0"),
    "epsilon": (1.5, ValueError, r"Expected a finite `epsilon` in \[0.0, 1.0\], got 1.5"),
    "initial_random": (-1, ValueError, r"Expected `initial_random` >= 0, got -1"),
    "refit_max_iter": (0, ValueError, r"Expected `refit_max_iter` >= 1, got 0"),
    "refit_every": (0, ValueError, r"Expected `refit_every` >= 1, got 0"),
    "fit_policies": (1, ValueError, r"Expected `fit_policies` >= 2, got 1"),
    "priors": ({"bias": (0.1, 2.0)}, TypeError, r"Expected `priors` to be a GPPriors or None"),
    "prior_mean": ("median", ValueError, r"Expected `prior_mean` in .*got 'median'"),
    "independent_prior": (
        (1.0, 0.0),
        ValueError,
        r"positive `independent_prior`, got \(1.0, 0.0\)",
    ),
    "ope_trust": ("sometimes", ValueError, r"Expected `ope_trust` in .*got 'sometimes'"),
    "trust_priors": (2.0, TypeError, r"Expected `trust_priors` to be a TrustPriors or None"),
}


def _problem(k: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(k, 3, generator=g, dtype=torch.float64)
    ope = torch.randn(k, generator=g, dtype=torch.float64) * 3 + 10
    return torch.cdist(pts, pts), ope


def _run(sel: ActivePolicySelector, n: int = 8) -> list[int]:
    seq = []
    for i in range(n):
        k = sel.suggest()
        seq.append(k)
        sel.observe(k, 10.0 + 0.3 * ((7 * i + k) % 5))
    return seq


def test_every_field_has_its_check_pinned():
    assert set(BAD) == {f.name for f in dataclasses.fields(SelectorConfig)}


@pytest.mark.parametrize("field", sorted(BAD))
def test_each_field_is_checked_by_the_config_and_the_selector(field):
    value, exc, match = BAD[field]
    with pytest.raises(exc, match=match):
        SelectorConfig(**{field: value})
    with pytest.raises(exc, match=match):
        dataclasses.replace(SelectorConfig(), **{field: value})
    d, ope = _problem(3)
    with pytest.raises(exc, match=match):
        ActivePolicySelector(d, ope=ope, **{field: value})


def test_fields_are_normalised_and_frozen():
    config = SelectorConfig(sqrt_beta=3, independent_prior=[2, 50])
    assert config.sqrt_beta == 3.0 and isinstance(config.sqrt_beta, float)
    assert config.independent_prior == (2.0, 50.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.sqrt_beta = 4.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        SelectorConfig("gp")  # type: ignore[misc]  # fields are keyword-only


def test_the_selector_defaults_are_the_config_defaults():
    d, ope = _problem()
    assert ActivePolicySelector(d, ope=ope).config == SelectorConfig()


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"sqrt_beta": 3.0, "noise": "homoscedastic", "seed": 4},
        {"model": "independent", "acquisition": "thompson", "independent_prior": (2.0, 100.0)},
        {"acquisition": "epsilon_greedy", "epsilon": 0.5, "priors": GPPriors(bias=(0.2, 2.0))},
        {"ope_trust": "outlier", "trust_priors": TrustPriors(outlier_shape=2.0), "seed": 1},
        {"refit_every": 2, "refit_max_iter": 3, "fit_policies": None, "prior_mean": "constant"},
    ],
)
def test_keyword_and_config_calls_give_the_same_selector(options):
    d, ope = _problem()
    by_keyword = ActivePolicySelector(d, ope=ope, **options)
    by_config = ActivePolicySelector(d, ope=ope, config=SelectorConfig(**options))
    mixed = ActivePolicySelector(
        d, ope=ope, config=SelectorConfig(**{**options, "seed": 123}), seed=options.get("seed", 0)
    )
    assert by_keyword.config == by_config.config == mixed.config == SelectorConfig(**options)
    seqs = [_run(s) for s in (by_keyword, by_config, mixed)]
    assert seqs[0] == seqs[1] == seqs[2]
    for other in (by_config, mixed):
        torch.testing.assert_close(other.posterior()[0], by_keyword.posterior()[0], rtol=0, atol=0)
        a, b = other.state_dict(), by_keyword.state_dict()
        assert a["config"] == b["config"] and a["priors"] == b["priors"]


def test_overrides_replace_fields_of_the_config():
    d, ope = _problem()
    sel = ActivePolicySelector(d, ope=ope, config=SelectorConfig(sqrt_beta=2.0, seed=3), seed=5)
    assert sel.config == SelectorConfig(sqrt_beta=2.0, seed=5)


def test_refused_selector_arguments():
    d, ope = _problem(3)
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['sqrt_betta'\]"):
        ActivePolicySelector(d, ope=ope, sqrt_betta=3.0)
    with pytest.raises(
        TypeError, match="Expected `config` to be a SelectorConfig or None, got dict"
    ):
        ActivePolicySelector(d, ope=ope, config={"sqrt_beta": 3.0})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="Pass the GPyTorch kernel object itself"):
        ActivePolicySelector(d, ope=ope, kernel="custom")
    with pytest.raises(ValueError, match="Expected the GPyTorch kernel object as `kernel=`"):
        ActivePolicySelector(d, ope=ope, config=SelectorConfig(kernel="custom"))
    with pytest.raises(TypeError, match="pass the object to ActivePolicySelector"):
        SelectorConfig(kernel=scaled_distance_kernel(d))  # type: ignore[arg-type]


def test_a_kernel_object_gives_a_custom_config():
    d, ope = _problem()
    kernel = scaled_distance_kernel(d)
    sel = ActivePolicySelector(d, ope=ope, kernel=kernel)
    assert sel.config.kernel == "custom"
    same = ActivePolicySelector(d, ope=ope, config=sel.config, kernel=kernel)
    assert _run(sel) == _run(same)


def test_plain_data_round_trip():
    config = SelectorConfig(
        sqrt_beta=3.0,
        priors=GPPriors(ope_noise=(0.5, 4.0)),
        trust_priors=TrustPriors(support_growth=(2.0, 1.0)),
        ope_trust="outlier",
    )
    data = json.loads(json.dumps(config.to_dict()))
    assert SelectorConfig.from_dict(data) == config
    assert SelectorConfig.from_dict({}) == SelectorConfig()
    with pytest.raises(ValueError, match=r"Unknown selector options \['beta'\]"):
        SelectorConfig.from_dict({"beta": 1.0})
    with pytest.raises(TypeError, match="Expected selector options as a dict"):
        SelectorConfig.from_dict([("sqrt_beta", 1.0)])  # type: ignore[arg-type]


def test_item_access_of_the_old_dict_config_is_deprecated():
    d, ope = _problem(3)
    sel = ActivePolicySelector(d, ope=ope, variance_bandwidth=0.5)
    with pytest.warns(DeprecationWarning, match=r"use `selector.config.variance_bandwidth`"):
        assert sel.config["variance_bandwidth"] == 0.5
    with pytest.warns(DeprecationWarning), pytest.raises(KeyError):
        sel.config["nope"]


def test_the_state_layout_is_that_of_before():
    """A state keeps the 0.2 layout: the same "config" keys, priors and trust beside them."""
    d, ope = _problem()
    state = ActivePolicySelector(d, ope=ope, priors=GPPriors()).state_dict()
    assert list(state["config"]) == [
        "model",
        "acquisition",
        "seed",
        "kernel",
        "noise",
        "variance_bandwidth",
        "tie_noise",
        "sqrt_beta",
        "epsilon",
        "initial_random",
        "refit_max_iter",
        "refit_every",
        "fit_policies",
        "prior_mean",
        "independent_prior",
    ]
    assert state["priors"] == GPPriors().to_dict()
    assert state["trust"] == {"kind": "shared", "support": None, "priors": None}


def test_a_state_written_before_the_config_loads_and_continues_identically():
    """`data/selector_state_0.2.pt` was written by main at 62a32da (before SelectorConfig).

    A K=5 GP with OPE standard errors, names, `seed=7, sqrt_beta=3.0, noise="homoscedastic",
    priors=GPPriors(bias=(0.2, 2.0)), ope_trust="outlier",
    trust_priors=TrustPriors(outlier_shape=2.0)`, after six returns and one suggestion; then
    five more suggestions (each observed, return `10 + 0.1 i`) and the posterior mean.
    """
    saved = torch.load(DATA / "selector_state_0.2.pt", weights_only=True)
    state = saved["state"]
    sel = ActivePolicySelector(torch.zeros(1, 1))
    sel.load_state_dict(copy.deepcopy(state))
    assert sel.config == SelectorConfig(
        seed=7,
        sqrt_beta=3.0,
        noise="homoscedastic",
        priors=GPPriors(bias=(0.2, 2.0), nugget=None, ope_bias=None, ope_noise=(1.0, 5.0)),
        ope_trust="outlier",
        trust_priors=TrustPriors(outlier_shape=2.0),
    )
    assert sel.names == list("abcde")
    nxt = []
    for i in range(5):
        k = sel.suggest()
        nxt.append(k)
        sel.observe(k, 10.0 + 0.1 * i)
    assert nxt == saved["suggestions"].tolist()
    torch.testing.assert_close(sel.posterior()[0], saved["mean"], rtol=1e-12, atol=0)


def test_states_without_trust_or_late_options_load():
    """Early 0.2 states have no "trust", "variance_bandwidth" or "fit_policies"."""
    d, ope = _problem()
    a = ActivePolicySelector(d, ope=ope, seed=2)
    _run(a, 5)
    state = a.state_dict()
    del state["trust"]
    del state["config"]["variance_bandwidth"], state["config"]["fit_policies"]
    b = ActivePolicySelector(d, ope=ope, seed=9, sqrt_beta=1.0)
    b.load_state_dict(state)
    assert b.config == SelectorConfig(seed=2)
    assert _run(a, 4) == _run(b, 4)


def test_make_model_is_a_pure_function_of_its_inputs():
    d, _ = _problem(5)
    support = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
    config = SelectorConfig(ope_trust="support", noise="homoscedastic")
    one = make_model(config, d, num_ope_sources=1, support=support)
    two = make_model(config, d, num_ope_sources=1, support=support)
    assert isinstance(one, PolicyGP) and one is not two
    assert one.trust is not None and one.trust.use_support
    for (n1, t1), (n2, t2) in zip(one.state_dict().items(), two.state_dict().items(), strict=True):
        assert n1 == n2
        torch.testing.assert_close(t1, t2, rtol=0, atol=0, equal_nan=True)
    assert make_model(SelectorConfig(), d, num_ope_sources=1).trust is None
    kernel = scaled_distance_kernel(d)
    custom = make_model(SelectorConfig(kernel="custom"), d, kernel=kernel)
    assert custom.kernel_name == "custom"
    assert custom.covar_module.kernels[0] is not kernel  # a copy
    with pytest.raises(ValueError, match="exactly when config.kernel is 'custom'"):
        make_model(SelectorConfig(kernel="custom"), d)
    with pytest.raises(ValueError, match="exactly when config.kernel is 'custom'"):
        make_model(SelectorConfig(), d, kernel=kernel)


def test_make_acquisition_binds_the_config_parameters():
    g = torch.Generator()
    assert make_acquisition(SelectorConfig(sqrt_beta=2.0), g) == acq.UCB(sqrt_beta=2.0)
    greedy = make_acquisition(SelectorConfig(acquisition="epsilon_greedy", epsilon=0.25), g)
    assert greedy == acq.EpsilonGreedy(epsilon=0.25, generator=g) and greedy.generator is g
    assert make_acquisition(SelectorConfig(acquisition="thompson"), g) == acq.Thompson(g)
    assert make_acquisition(SelectorConfig(acquisition="uniform"), g) == acq.Uniform(g)
    assert make_acquisition(SelectorConfig(acquisition="ei"), g) == acq.EI()


def test_the_names_a_config_checks_are_the_models_own():
    """`_names` (torch-free) holds each setting's names once; the models that implement them
    take exactly those."""
    import typing

    from torchrl_aops.selection import _names
    from torchrl_aops.selection.models.kernels import COMPONENTS
    from torchrl_aops.selection.models.trust import TRUST_NAMES, TrustName

    assert tuple(COMPONENTS) == _names.KERNEL_NAMES == typing.get_args(_names.KernelName)
    assert TRUST_NAMES == _names.TRUST_NAMES == typing.get_args(TrustName)
    for literal, names in ((_names.ModelName, _names.MODEL_NAMES),
                           (_names.NoiseModel, _names.NOISE_NAMES),
                           (_names.MeanModel, _names.MEAN_NAMES)):  # fmt: skip
        assert typing.get_args(literal) == names
    for kernel in _names.KERNEL_NAMES:  # each name a config takes, a GP takes too
        d = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
        make_model(SelectorConfig(kernel=kernel), d)


def test_a_config_is_made_and_checked_without_torch():
    """The command line and the run settings make and check a SelectorConfig before any
    model exists: neither torch nor GPyTorch is imported for it (a fresh interpreter)."""
    from aops_helpers import fresh_python

    code = (
        "import sys\n"
        "from torchrl_aops.selection.config import SelectorConfig\n"
        "c = SelectorConfig.from_dict({'noise': 'homoscedastic', 'acquisition': 'ei',\n"
        "                              'priors': {'nugget': [0.3, 2.0]},\n"
        "                              'trust_priors': {'outlier_shape': 2.0}})\n"
        "assert SelectorConfig.from_dict(c.to_dict()) == c\n"
        "try:\n"
        "    SelectorConfig(kernel='matern7')\n"
        "except ValueError as err:\n"
        "    assert 'kernel' in str(err)\n"
        "else:\n"
        "    raise SystemExit('not refused')\n"
        "loaded = [m for m in ('torch', 'gpytorch') if m in sys.modules]\n"
        "assert not loaded, loaded\n"
        "print('ok')\n"
    )
    assert fresh_python(code) == "ok"
