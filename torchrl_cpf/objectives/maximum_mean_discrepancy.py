"""The sample MMD between two sets of actions, as BEAR uses it for support matching."""
from __future__ import annotations

import math

import torch
from torch import Tensor

KERNELS = ("gaussian", "laplacian")


def maximum_mean_discrepancy(
    x: Tensor, y: Tensor, kernel: str = "gaussian", sigma: float = 50.0
) -> Tensor:
    """``sqrt(mean k(x, x') + mean k(y, y') - 2 mean k(x, y) + 1e-6)`` per batch element.

    The kernels are BEAR's (and OSRL's) exactly: ``gaussian`` ``k(u, v) = exp(-|u - v|^2 /
    (2 sigma))`` and ``laplacian`` ``k(u, v) = exp(-|u - v|_1 / (2 sigma))`` (``sigma`` enters
    linearly, not squared). The means run over all sample pairs (the V-statistic, diagonals
    included), and ``1e-6`` keeps the square root differentiable at 0.

    Args:
        x: ``[*batch, n, d]`` samples.
        y: ``[*batch, m, d]`` samples.
        kernel: ``"gaussian"`` (OSRL's default) or ``"laplacian"``.
        sigma: kernel width (OSRL: 50).

    Returns:
        ``[*batch]`` discrepancies.

    Examples:
        >>> x = torch.zeros(1, 3, 2)
        >>> round(float(maximum_mean_discrepancy(x, x)), 6)               # sqrt(1e-6)
        0.001
        >>> y = torch.ones(1, 3, 2)
        >>> expected = (2 - 2 * math.exp(-2 / 100) + 1e-6) ** 0.5
        >>> abs(float(maximum_mean_discrepancy(x, y, sigma=50.0)) - expected) < 1e-6
        True
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not sigma > 0:
        raise ValueError(f"sigma must be a number > 0, got {sigma!r}")
    if not math.isfinite(sigma):
        raise ValueError(f"sigma must be finite, got {sigma!r}")
    if x.dim() < 2 or y.dim() < 2 or x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"x and y must be [*batch, n, d] with the same d, got {tuple(x.shape)} and "
            f"{tuple(y.shape)}"
        )

    def mean_kernel(a: Tensor, b: Tensor) -> Tensor:
        diff = a.unsqueeze(-2) - b.unsqueeze(-3)  # [*batch, n, m, d]
        if kernel == "gaussian":
            dist = diff.square().sum(-1)
        else:
            dist = diff.abs().sum(-1)
        return torch.exp(dist / (-2.0 * sigma)).mean(dim=(-2, -1))

    mmd_sq = mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y)
    return (mmd_sq + 1e-6).sqrt()
