"""Tests for torchrl_aops.offline.weights: the one weight hash and weight signature."""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import pytest
import torch
from torch import nn

from torchrl_aops.offline.weights import policy_weights_hash, weights_signature


def mlp(seed: int, hidden: int = 8) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(3, hidden), nn.Tanh(), nn.Linear(hidden, 1))


def test_hash_is_sha256_of_keys_dtypes_shapes_and_bytes():
    w = torch.tensor([1.0, 2.0])
    expected = hashlib.sha256()
    expected.update(b"w")
    expected.update(b"|torch.float32|(2,)|")
    expected.update(w.numpy().tobytes())
    assert policy_weights_hash({"w": w}) == expected.hexdigest()
    assert len(policy_weights_hash({"w": w})) == 64


def test_equal_weights_equal_hash_whatever_the_key_order_or_device_copy():
    a = mlp(0).state_dict()
    reordered = OrderedDict(reversed(list(a.items())))
    cloned = {k: v.clone() for k, v in a.items()}
    assert policy_weights_hash(a) == policy_weights_hash(reordered) == policy_weights_hash(cloned)
    assert policy_weights_hash(mlp(0)) == policy_weights_hash(mlp(0))  # same module, same hash


def test_any_change_changes_the_hash():
    base = mlp(0).state_dict()
    h = policy_weights_hash(base)
    nudged = {k: v.clone() for k, v in base.items()}
    nudged["0.weight"][0, 0] += 1e-7  # one float's last bits
    assert policy_weights_hash(nudged) != h
    assert policy_weights_hash({k: v.double() for k, v in base.items()}) != h  # dtype
    flat = {k: v.reshape(-1) for k, v in base.items()}
    assert policy_weights_hash(flat) != h  # shape, same bytes
    renamed = {("x" + k): v for k, v in base.items()}
    assert policy_weights_hash(renamed) != h  # names
    assert policy_weights_hash(mlp(1)) != policy_weights_hash(mlp(0))


def test_non_tensor_entries_are_ignored_and_modules_cover_their_structure():
    w = {"w": torch.ones(2)}
    assert policy_weights_hash({**w, "step": 3, "note": "x"}) == policy_weights_hash(w)
    # equal tensors, different architectures: a module's hash sees its structure
    relu = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 1))
    tanh = mlp(0)
    relu.load_state_dict(tanh.state_dict())
    assert policy_weights_hash(relu.state_dict()) == policy_weights_hash(tanh.state_dict())
    assert policy_weights_hash(relu) != policy_weights_hash(tanh)


def test_signature_names_one_architecture():
    assert weights_signature(mlp(0)) == weights_signature(mlp(1))  # other values, same shapes
    assert weights_signature(mlp(0)) != weights_signature(mlp(0, hidden=9))
    assert weights_signature(mlp(0)) == weights_signature(mlp(0).state_dict())
    sig = weights_signature({"w": torch.zeros(2, 3, dtype=torch.float64), "n": 1})
    assert sig == (("w", (2, 3), torch.float64),)


@pytest.mark.parametrize("bad", [3, "weights", [torch.zeros(1)]])
def test_bad_input_names_what_was_expected(bad):
    with pytest.raises(TypeError, match="Expected an nn.Module or a state dict"):
        policy_weights_hash(bad)
    with pytest.raises(TypeError, match=f"got {type(bad).__name__}"):
        weights_signature(bad)
