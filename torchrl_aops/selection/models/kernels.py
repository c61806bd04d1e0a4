"""GPyTorch kernels over a finite set of policies, from a policy-distance matrix."""

from __future__ import annotations

import math

import numpy as np
import torch
from gpytorch.kernels import ConstantKernel, Kernel, ScaleKernel
from gpytorch.priors import Prior

from ...errors import ArgumentError
from .._names import KernelName as KernelName
from ..distances import as_distance_matrix
from .priors import InverseGammaPrior

__all__ = [
    "COMPONENTS",
    "KernelName",
    "PolicyDistanceKernel",
    "matern_shape",
    "mean_distance",
    "median_distance",
    "policy_kernel",
    "scaled_distance_kernel",
    "shape_and_derivative",
]

# Each kernel as a weighted sum of Matérn shapes: (smoothness nu, weight) pairs (inf: RBF).
COMPONENTS: dict[str, tuple[tuple[float, float], ...]] = {
    "matern12+52": ((0.5, 0.2), (2.5, 0.8)),
    "matern12": ((0.5, 1.0),),
    "matern32": ((1.5, 1.0),),
    "matern52": ((2.5, 1.0),),
    "rbf": ((math.inf, 1.0),),
}


def _off_diagonal(d: torch.Tensor) -> torch.Tensor:
    """The positive distances between distinct policies (upper triangle)."""
    k = d.shape[0]
    iu = torch.triu_indices(k, k, 1)
    off = d[iu[0], iu[1]]
    return off[off > 0]


def median_distance(distances: torch.Tensor) -> float:
    """The median positive distance between distinct policies (1 if there is none)."""
    off = _off_diagonal(distances)
    return float(off.median()) if off.numel() else 1.0


def mean_distance(distances: torch.Tensor) -> float:
    """The mean positive distance between distinct policies (1 if there is none)."""
    off = _off_diagonal(distances)
    return float(off.double().mean()) if off.numel() else 1.0


def matern_shape(nu: float, scaled, *, with_derivative: bool = False):
    """Matérn kernel of smoothness `nu` (0.5, 1.5, 2.5; inf: RBF) of `distance / lengthscale`.

    The one definition of the shapes, for torch tensors (the GPyTorch kernel)
    and NumPy arrays (the GP's analytic objective) alike.

    Args:
        nu: smoothness; `math.inf` for the RBF kernel.
        scaled: distances divided by the length-scale, tensor or array of any shape.
        with_derivative: also return the derivative with respect to the log
            length-scale.

    Returns:
        The kernel values (same shape as `scaled`), and with `with_derivative`
        their derivative with respect to `log lengthscale`.

    Examples:
        >>> import numpy as np
        >>> matern_shape(0.5, np.array([0.0, 1.0])).round(4)
        array([1.    , 0.3679])
        >>> matern_shape(2.5, torch.tensor([0.0, 1.0])).round(decimals=4)
        tensor([1.0000, 0.5240])
    """
    exp = torch.exp if isinstance(scaled, torch.Tensor) else np.exp
    r = scaled
    if nu == 0.5:
        e = exp(-r)
        value, deriv = e, (e * r if with_derivative else None)
    elif nu == 1.5:
        z = math.sqrt(3.0) * r
        e = exp(-z)
        value, deriv = (1.0 + z) * e, (z * z * e if with_derivative else None)
    elif nu == 2.5:
        z = math.sqrt(5.0) * r
        e = exp(-z)
        value = (1.0 + z + z * z / 3.0) * e
        deriv = (z * z / 3.0) * (1.0 + z) * e if with_derivative else None
    else:
        e = exp(-0.5 * r * r)
        value, deriv = e, (r * r * e if with_derivative else None)
    return (value, deriv) if with_derivative else value


def shape(components, scaled: np.ndarray) -> np.ndarray:
    """`sum_c w_c k_c(r)` of `r = distance / lengthscale` (:func:`shape_and_derivative` without
    the derivative)."""
    (nu, w), *rest = components
    e = matern_shape(nu, scaled)
    if w != 1.0:
        e = w * e
    for nu, w in rest:
        e += w * matern_shape(nu, scaled)
    return e


def shape_and_derivative(components, scaled: np.ndarray):
    """`sum_c w_c k_c(r)` of `r = distance / lengthscale`, and its derivative w.r.t. log(l).

    Args:
        components: `(smoothness, weight)` pairs, see :data:`COMPONENTS`.
        scaled: scaled distances.
    """
    (nu, w), *rest = components
    e, de = matern_shape(nu, scaled, with_derivative=True)
    if w != 1.0:  # a single kernel (weight 1) costs no extra pass over the (K, K) matrix
        e, de = w * e, w * de
    for nu, w in rest:
        ec, dc = matern_shape(nu, scaled, with_derivative=True)
        e += w * ec
        de += w * dc
    return e, de


class PolicyDistanceKernel(Kernel):
    """Stationary kernel of a precomputed distance between policies.

    Inputs are policy indices as floats of shape `(n, 1)`; the kernel looks up
    `d = distances[i, j] / lengthscale` and returns `exp(-d)` (Matérn 1/2, the
    A-OPS choice), `(1 + √3 d) exp(-√3 d)` (Matérn 3/2),
    `(1 + √5 d + 5/3 d²) exp(-√5 d)` (Matérn 5/2), `exp(-d² / 2)` (RBF), or
    `0.2 * Matérn 1/2 + 0.8 * Matérn 5/2` (`"matern12+52"`, the package's
    default: smooth at the scale of the length-scale, with the rough component
    keeping close-by policies apart). The mean Euclidean distance between
    action fingerprints is a metric of negative type, so Matérn 1/2 of it is
    positive semi-definite for every length-scale; the others need not be,
    which the model's jitter absorbs.

    Args:
        distances: `(K, K)` symmetric non-negative distance matrix.
        kernel: one of `"matern12+52"`, `"matern12"`, `"matern32"`,
            `"matern52"`, `"rbf"`.
        **kwargs: passed to :class:`gpytorch.kernels.Kernel`
            (`lengthscale_prior`, `lengthscale_constraint`, ...).

    Examples:
        >>> import torch
        >>> k = PolicyDistanceKernel(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), "matern12")
        >>> k.lengthscale = 1.0
        >>> x = torch.arange(2.0).unsqueeze(-1)
        >>> k(x).to_dense().detach()
        tensor([[1.0000, 0.3679],
                [0.3679, 1.0000]])
    """

    has_lengthscale = True
    distances: torch.Tensor  # `(K, K)`, a registered buffer

    def __init__(self, distances, kernel: KernelName = "matern12+52", **kwargs):
        if kernel not in COMPONENTS:
            raise ArgumentError(f"Expected `kernel` in {sorted(COMPONENTS)}, got {kernel!r}.")
        super().__init__(**kwargs)
        self.kernel_name = kernel
        self.components = COMPONENTS[kernel]
        # Full precision whatever the default dtype: `forward` casts to the length-scale's dtype.
        self.register_buffer("distances", as_distance_matrix(distances).to(torch.float64))

    @property
    def num_policies(self) -> int:
        return self.distances.shape[0]

    def set_distances(self, distances) -> None:
        """Replace the distance matrix (for instance when a policy is added)."""
        d = as_distance_matrix(distances)
        self.distances = d.to(device=self.distances.device, dtype=self.distances.dtype)

    def shape_function(self, scaled: torch.Tensor) -> torch.Tensor:
        """The kernel as a function of `distance / lengthscale`."""
        (nu, w), *rest = self.components
        out = w * matern_shape(nu, scaled)
        for nu, w in rest:
            out = out + w * matern_shape(nu, scaled)
        return out

    def forward(self, x1, x2, diag: bool = False, last_dim_is_batch: bool = False, **params):
        if last_dim_is_batch:
            raise NotImplementedError("PolicyDistanceKernel does not support last_dim_is_batch.")
        i1 = x1[..., 0].long()
        i2 = x2[..., 0].long()
        d = self.distances.to(self.lengthscale.dtype)
        ls = self.lengthscale.squeeze(-1)
        if diag:
            return self.shape_function(d[i1, i2] / ls)
        return self.shape_function(d[i1.unsqueeze(-1), i2.unsqueeze(-2)] / ls.unsqueeze(-1))


def policy_kernel(
    distances,
    kernel: KernelName = "matern12+52",
    *,
    lengthscale_prior: Prior | None = None,
    outputscale_prior: Prior | None = None,
    bias_prior: Prior | None = None,
) -> Kernel:
    """The A-OPS covariance: `sigma_k^2 * k(d / l) + bias`, as GPyTorch kernels.

    Returns `ScaleKernel(PolicyDistanceKernel) + ConstantKernel`, the constant
    (bias) kernel carrying its own trainable variance as in the authors' code.
    """
    base = PolicyDistanceKernel(distances, kernel, lengthscale_prior=lengthscale_prior)
    return ScaleKernel(base, outputscale_prior=outputscale_prior) + ConstantKernel(
        constant_prior=bias_prior
    )


def scaled_distance_kernel(
    distances,
    kernel: KernelName = "matern12+52",
    *,
    outputscale: tuple[float, float] = (0.5, 2.0),
    lengthscale: tuple[float, float] = (1.0, 2.0),
) -> ScaleKernel:
    """`ScaleKernel(PolicyDistanceKernel)` with the built-in kernel's priors and initial values.

    A building block for combined kernels (pass the sum to `kernel=` of
    :class:`~torchrl_aops.selection.models.gp.PolicyGP` or
    :class:`~torchrl_aops.ActivePolicySelector`): the length-scale starts at
    the median distance under an inverse-gamma prior whose mode is
    `lengthscale[0]` times that median, the output scale at 1 under an
    inverse-gamma prior of mode `outputscale[0]` (standardised units), the
    defaults of :class:`~torchrl_aops.selection.models.gp.GPPriors`.

    Args:
        distances: `(K, K)` policy distances.
        kernel: the shape, as for :class:`PolicyDistanceKernel`.
        outputscale: `(mode, alpha)` of the output-scale prior.
        lengthscale: `(mode relative to the median distance, alpha)` of the
            length-scale prior.

    Examples:
        >>> import torch
        >>> fp = torch.tensor([[0.0, 1.0, 3.0], [1.0, 0.0, 2.0], [3.0, 2.0, 0.0]])
        >>> steps = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]])
        >>> k = scaled_distance_kernel(fp) + scaled_distance_kernel(steps, "matern12")
        >>> x = torch.arange(3.0).unsqueeze(-1)
        >>> k(x).to_dense().shape
        torch.Size([3, 3])
    """
    d = as_distance_matrix(distances)
    median = median_distance(d)
    base = PolicyDistanceKernel(
        d,
        kernel,
        lengthscale_prior=InverseGammaPrior.from_mode(lengthscale[0] * median, lengthscale[1]),
    )
    scaled = ScaleKernel(base, outputscale_prior=InverseGammaPrior.from_mode(*outputscale))
    with torch.no_grad():
        base.lengthscale = median
        scaled.outputscale = 1.0
    return scaled
