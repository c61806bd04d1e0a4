"""Tests for torchrl_aops.selection.returns: the one rule for an episodic return."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchrl_aops.selection import observations
from torchrl_aops.selection.returns import MAX_ABS_RETURN, check_return


@pytest.mark.parametrize(
    "value",
    [3, -141.7, np.float32(2.5), np.int64(-4), torch.tensor(1.5), torch.tensor([[2.0]]),
     np.array([7.0]), MAX_ABS_RETURN, -MAX_ABS_RETURN],
)  # fmt: skip
def test_a_real_number_comes_back_as_a_float(value):
    out = check_return(value)
    assert type(out) is float and out == float(np.asarray(value).reshape(()))


@pytest.mark.parametrize(
    ("value", "error", "match"),
    [
        (math.nan, ValueError, r"Expected `RETURN` to be finite, got nan for policy 3; drop"),
        (-math.inf, ValueError, r"finite, got -inf"),
        (torch.tensor(math.inf), ValueError, r"finite, got inf"),
        (2e100, ValueError, r"magnitude at most 1e\+100, got 2e\+100 for policy 3: .*rescale"),
        ("1.0", TypeError, r"Expected `RETURN` to be a real number for policy 3, got str"),
        (True, TypeError, r"real number for policy 3, got bool"),
        (None, TypeError, r"got NoneType"),
        (torch.tensor([1.0, 2.0]), ValueError, r"one return for `RETURN` for policy 3, got 2 "),
        (np.zeros((2, 2)), ValueError, r"got 4 \(shape \(2, 2\)\)"),
    ],
)
def test_what_is_refused_names_the_value_and_whose_it_is(value, error, match):
    with pytest.raises(error, match=match):
        check_return(value, name="RETURN", of="policy 3")


def test_observations_gives_the_same_rule_at_its_old_place():
    assert observations.check_return is check_return
    assert observations.MAX_ABS_RETURN == MAX_ABS_RETURN


def test_the_rule_imports_no_torch():
    code = (
        "import sys\n"
        "from torchrl_aops.selection.returns import check_return\n"
        "assert check_return(-1) == -1.0\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
