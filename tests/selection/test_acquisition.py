"""Acquisition functions against hand-worked posteriors."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_aops import acquisition as acq
from torchrl_aops.selection.posterior import PolicyPosterior


def _post(mean, var, cov=None):
    mean = torch.tensor(mean, dtype=torch.float64)
    c = (
        torch.diag(torch.tensor(var, dtype=torch.float64))
        if cov is None
        else torch.tensor(cov, dtype=torch.float64)
    )
    return PolicyPosterior(mean, c)


def test_ucb_by_hand():
    p = _post([1.0, 0.5, 0.0], [0.0, 0.04, 1.0])
    torch.testing.assert_close(
        acq.upper_confidence_bound(p, 5.0), torch.tensor([1.0, 1.5, 5.0], dtype=torch.float64)
    )
    assert acq.select(acq.upper_confidence_bound(p, 0.0)) == 0
    assert acq.select(acq.upper_confidence_bound(p, 5.0)) == 2


def test_expected_improvement_by_hand():
    # incumbent 1.0; policy 1 has mean 0 and std 2: EI = -1*Phi(-0.5) + 2*phi(-0.5)
    p = _post([1.0, 0.0], [0.0, 4.0])
    ei = acq.expected_improvement(p)
    phi = math.exp(-0.125) / math.sqrt(2 * math.pi)
    cdf = 0.5 * (1 + math.erf(-0.5 / math.sqrt(2)))
    assert float(ei[1]) == pytest.approx(-1.0 * cdf + 2.0 * phi, rel=1e-10)
    assert float(ei[0]) == 0.0


def test_thompson_samples_follow_the_joint_posterior():
    cov = [[1.0, 0.9], [0.9, 1.0]]
    p = _post([0.0, 0.3], [1.0, 1.0], cov)
    g = torch.Generator().manual_seed(0)
    s = p.sample(20000, g)
    assert float(torch.corrcoef(s.T)[0, 1]) == pytest.approx(0.9, abs=0.02)
    wins = sum(acq.select(acq.thompson(p, g), g) == 1 for _ in range(2000)) / 2000
    # P(mu_1 > mu_0) = Phi(0.3 / sqrt(2 - 1.8))
    expected = 0.5 * (1 + math.erf(0.3 / math.sqrt(0.2) / math.sqrt(2)))
    assert wins == pytest.approx(expected, abs=0.04)


def test_epsilon_greedy_and_uniform():
    p = _post([0.0, 1.0, 0.5], [1.0, 1.0, 1.0])
    g = torch.Generator().manual_seed(0)
    picks = [acq.select(acq.epsilon_greedy(p, 0.0, g), g) for _ in range(50)]
    assert set(picks) == {1}
    picks = [acq.select(acq.uniform(p, g), g) for _ in range(600)]
    counts = [picks.count(i) for i in range(3)]
    assert min(counts) > 150


def test_select_breaks_ties_at_random():
    g = torch.Generator().manual_seed(0)
    picks = {acq.select(torch.tensor([1.0, 1.0, 0.0]), g) for _ in range(50)}
    assert picks == {0, 1}


def test_probability_best_by_hand():
    p = _post([0.0, 0.0, -10.0], [1.0, 1.0, 1e-6])
    pb = p.probability_best(20000, torch.Generator().manual_seed(1))
    assert float(pb[0]) == pytest.approx(0.5, abs=0.02) and float(pb[2]) == 0.0
    # E[max(a, b) - a] for iid N(0,1) is 1/sqrt(pi)
    assert p.expected_regret(0, 40000, torch.Generator().manual_seed(2)) == pytest.approx(
        1 / math.sqrt(math.pi), abs=0.02
    )


def test_one_registry_of_acquisition_names():
    import typing

    from torchrl_aops.selection._names import ACQUISITION_NAMES
    from torchrl_aops.selection.acquisition import (
        ACQUISITIONS,
        AcquisitionName,
        check_acquisition,
    )

    assert typing.get_args(AcquisitionName) == tuple(ACQUISITIONS) == ACQUISITION_NAMES
    for name in ACQUISITIONS:
        assert check_acquisition(name) == name
    with pytest.raises(ValueError, match="Expected `acquisition` in"):
        check_acquisition("greedy")


# ---------------------------------------------------------------------- bound acquisitions
def _seeded(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_bound_acquisitions_give_the_pure_functions_scores():
    p = _post([1.0, 0.5, 0.0], [0.0, 0.04, 1.0], [[0.0, 0, 0], [0, 0.04, 0.01], [0, 0.01, 1.0]])
    torch.testing.assert_close(acq.UCB(sqrt_beta=2.0)(p), acq.upper_confidence_bound(p, 2.0))
    torch.testing.assert_close(acq.UCB()(p), acq.upper_confidence_bound(p))
    torch.testing.assert_close(acq.EI()(p), acq.expected_improvement(p))
    torch.testing.assert_close(acq.EI(best=0.7)(p), acq.expected_improvement(p, 0.7))
    for make, pure in [
        (lambda g: acq.Thompson(generator=g), lambda g: acq.thompson(p, g)),
        (lambda g: acq.Uniform(generator=g), lambda g: acq.uniform(p, g)),
        (
            lambda g: acq.EpsilonGreedy(epsilon=0.5, generator=g),
            lambda g: acq.epsilon_greedy(p, 0.5, g),
        ),
    ]:
        bound, g = make(_seeded(3)), _seeded(3)
        # Bound to the generator: each call draws on from it, like the pure function would.
        for _ in range(5):
            torch.testing.assert_close(bound(p), pure(g))


def test_the_registry_maps_names_to_constructors_of_their_own_parameters():
    import inspect

    params = {
        name: list(inspect.signature(kind).parameters) for name, kind in acq.ACQUISITIONS.items()
    }
    assert params == {
        "ucb": ["sqrt_beta"],
        "uniform": ["generator"],
        "ei": ["best"],
        "thompson": ["generator"],
        "epsilon_greedy": ["epsilon", "generator"],
    }
    pending = {name: kind.conditions_on_pending for name, kind in acq.ACQUISITIONS.items()}
    assert pending == {
        "ucb": True,
        "uniform": False,
        "ei": True,
        "thompson": False,
        "epsilon_greedy": True,
    }
    for kind in acq.ACQUISITIONS.values():
        assert issubclass(kind, acq.Acquisition)


def test_build_acquisition_offers_each_its_own_parameters():
    g = _seeded()
    options = {"sqrt_beta": 2.0, "epsilon": 0.3, "generator": g}
    assert acq.build_acquisition("ucb", **options) == acq.UCB(sqrt_beta=2.0)
    assert acq.build_acquisition("ei", **options) == acq.EI()
    assert acq.build_acquisition("thompson", **options).generator is g
    assert acq.build_acquisition("epsilon_greedy", **options) == acq.EpsilonGreedy(0.3, g)
    with pytest.raises(ValueError, match="Expected `acquisition` in"):
        acq.build_acquisition("greedy", **options)  # type: ignore[arg-type]


def test_bound_acquisitions_check_their_parameters():
    with pytest.raises(ValueError, match=r"Expected a finite `sqrt_beta` >= 0.0, got -1.0"):
        acq.UCB(sqrt_beta=-1.0)
    with pytest.raises(TypeError, match="Expected `sqrt_beta` to be a real number, got 'a'"):
        acq.UCB(sqrt_beta="a")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"`epsilon` in \[0.0, 1.0\], got 2.0"):
        acq.EpsilonGreedy(epsilon=2.0)
    with pytest.raises(TypeError, match="Expected `generator` to be a torch.Generator or None"):
        acq.Thompson(generator=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="Expected a finite `best`"):
        acq.EI(best=float("nan"))
    with pytest.raises(TypeError):
        acq.Acquisition()  # type: ignore[abstract]


def test_acquisition_scores_and_the_deprecated_registry_call_still_work():
    p = _post([1.0, 0.0], [0.0, 1.0])
    torch.testing.assert_close(
        acq.acquisition_scores("ucb", p, sqrt_beta=2.0), acq.upper_confidence_bound(p, 2.0)
    )
    with pytest.warns(DeprecationWarning, match=r"UCB\(sqrt_beta=5.0\)\(posterior\)"):
        old = acq.ACQUISITIONS["ucb"].scores(p, sqrt_beta=2.0, epsilon=0.1, generator=None)
    torch.testing.assert_close(old, acq.upper_confidence_bound(p, 2.0))
    with pytest.warns(DeprecationWarning):
        drawn = acq.ACQUISITIONS["uniform"].scores(p, generator=_seeded(1))
    torch.testing.assert_close(drawn, acq.uniform(p, _seeded(1)))


def test_expected_improvement_of_a_float32_posterior_with_a_zero_std():
    p = PolicyPosterior(torch.tensor([0.0, 0.0]), torch.diag(torch.tensor([1.0, 0.0])))
    ei = acq.expected_improvement(p)
    assert ei.dtype == torch.float32 and ei[1] == 0.0
    assert float(ei[0]) == pytest.approx(1 / math.sqrt(2 * math.pi), rel=1e-6)
