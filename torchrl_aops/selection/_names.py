"""The selector's setting names and defaults, without torch.

:class:`~torchrl_aops.selection.config.SelectorConfig` checks its fields against these
when it is made, and the modules that implement each setting (the GP, its kernels, the
trust model, the acquisitions) read theirs from here, so each name and default is
written once and a config can be made, checked and compared without importing torch or
GPyTorch (the command line and the run settings do, before any model exists).
"""

from __future__ import annotations

from typing import Literal

ModelName = Literal["gp", "independent"]
MODEL_NAMES: tuple[str, ...] = ("gp", "independent")

NoiseModel = Literal["heteroscedastic", "homoscedastic", "pooled"]
NOISE_NAMES: tuple[str, ...] = ("heteroscedastic", "homoscedastic", "pooled")

MeanModel = Literal["pessimistic", "constant"]
MEAN_NAMES: tuple[str, ...] = ("pessimistic", "constant")

KernelName = Literal["matern12+52", "matern12", "matern32", "matern52", "rbf"]
KERNEL_NAMES: tuple[str, ...] = ("matern12+52", "matern12", "matern32", "matern52", "rbf")
CUSTOM_KERNEL = "custom"  # the selector was given a GPyTorch kernel object

TrustName = Literal["shared", "support", "outlier", "support+outlier"]
TRUST_NAMES: tuple[str, ...] = ("shared", "support", "outlier", "support+outlier")

AcquisitionName = Literal["ucb", "uniform", "ei", "thompson", "epsilon_greedy"]
ACQUISITION_NAMES: tuple[str, ...] = ("ucb", "uniform", "ei", "thompson", "epsilon_greedy")

# UCB's exploration weight (5 in the paper) and epsilon-greedy's exploration rate.
DEFAULT_SQRT_BETA = 5.0
DEFAULT_EPSILON = 0.1

# Pooling distance of noise="pooled", as a fraction of the mean policy distance.
DEFAULT_VARIANCE_BANDWIDTH = 0.2

# Policies in the hyper-parameter fit beyond which it uses a subset (docs/scale.md).
DEFAULT_FIT_POLICIES = 1000
