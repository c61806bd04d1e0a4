"""Fingerprint distances against a hand computation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_aops.selection.distances import action_distances, as_distance_matrix


def test_euclidean_by_hand():
    a = np.array([[[0.0, 0.0], [1.0, 1.0]], [[3.0, 4.0], [1.0, 1.0]], [[0.0, 0.0], [2.0, 1.0]]])
    d = action_distances(a)
    assert float(d[0, 1]) == pytest.approx((5.0 + 0.0) / 2)
    assert float(d[0, 2]) == pytest.approx((0.0 + 1.0) / 2)
    assert float(d[1, 2]) == pytest.approx((5.0 + 1.0) / 2)
    torch.testing.assert_close(d, d.T)


def test_hamming_for_integer_actions_and_scale():
    a = torch.tensor([[0, 1, 2, 3], [0, 1, 0, 0], [1, 1, 2, 3]])
    d = action_distances(a)
    assert float(d[0, 1]) == pytest.approx(0.5) and float(d[0, 2]) == pytest.approx(0.25)
    cont = torch.tensor([[[0.0, 0.0]], [[2.0, 10.0]]])
    d2 = action_distances(cont, scale=torch.tensor([2.0, 10.0]))
    assert float(d2[0, 1]) == pytest.approx(2**0.5)


def test_chunking_does_not_change_the_result():
    a = torch.randn(9, 5, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(
        action_distances(a, chunk_size=2), action_distances(a, chunk_size=64)
    )


@pytest.mark.parametrize(
    "bad,match",
    [
        (np.zeros((2, 3)), "square"),
        (np.array([[0.0, -1.0], [-1.0, 0.0]]), "non-negative"),
        (np.array([[0.0, 1.0], [2.0, 0.0]]), "symmetric"),
        (np.array([[0.0, np.nan], [np.nan, 0.0]]), "finite"),
        (np.array([[1.0, 1.0], [1.0, 0.0]]), "zero diagonal"),
    ],
)
def test_bad_distance_matrices(bad, match):
    with pytest.raises(ValueError, match=match):
        as_distance_matrix(bad)


def test_bad_actions():
    with pytest.raises(ValueError, match="actions"):
        action_distances(torch.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        action_distances(torch.tensor([[[0.0]], [[float("nan")]]]))
    with pytest.raises(TypeError, match="actions"):
        action_distances("abc")
