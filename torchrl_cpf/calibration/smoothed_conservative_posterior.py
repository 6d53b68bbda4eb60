"""Differentiable (sigmoid-count) version of the conservative posterior, for fine-tuning."""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch

from torchrl_cpf.calibration.input_checks import (
    check_margins_and_costs,
    check_real_number,
    resolve_prior,
)

__all__ = ["SmoothedPosterior", "smoothed_conservative_posterior"]


class SmoothedPosterior(NamedTuple):
    """Sigmoid-count estimates (0-d tensors, differentiable w.r.t. the margins and the bias).

    Attributes:
        posterior: smoothed ``P^xi[c=1 | c_hat=0]`` of eq. (7).
        p_accept: smoothed ``P_Doff[c_hat=0]``.
        p_plus_unsafe: smoothed ``P+xi[c_hat=0 | c=1]``.
        p_minus_safe: smoothed ``P-xi[c_hat=0 | c=0]``.
        p_minus_unsafe: smoothed ``P-xi[c_hat=0 | c=1]``.
    """

    posterior: torch.Tensor
    p_accept: torch.Tensor
    p_plus_unsafe: torch.Tensor
    p_minus_safe: torch.Tensor
    p_minus_unsafe: torch.Tensor


def smoothed_conservative_posterior(
    margins: torch.Tensor,
    costs: torch.Tensor,
    bias: float | torch.Tensor = 0.0,
    *,
    xi: float = 0.1,
    temperature: float = 1.0,
    prior: float | Sequence[float] | torch.Tensor | None = None,
) -> SmoothedPosterior:
    """Eq. (7) and ``P_Doff[c_hat=0]`` with every hard count replaced by a sigmoid count.

    Each indicator ``1{x <= 0}`` of the hard counts (``x = d + b`` for acceptance,
    ``d + b - r`` for ``N+xi``, ``d + b + r`` for ``N-xi``, ``r = sqrt(2) * xi``) becomes
    ``sigmoid(-x / temperature)``. With ``temperature = 1`` the acceptance weight is exactly the
    softmax probability of ``c_hat = 0`` for the logits ``[0, d + b]``, the smoothing of the
    paper's eq. (10); smaller temperatures approach the hard counts (the limit ``temperature
    -> 0`` gives the hard counts except at ties). Sums are taken in log space, so the result
    stays finite and differentiable even when every sigmoid underflows.

    Args:
        margins: 1-D floating tensor of margins ``d_i`` (may require grad), finite.
        costs: 1-D tensor of binary costs (same length); both classes must be present.
        bias: the logit bias ``b`` (a finite float, or a tensor that may require grad).
        xi: ball radius ``>= 0``.
        temperature: sigmoid temperature ``> 0``.
        prior: ``None`` (empirical frequencies of *these* samples), ``prior(c=1)`` or
            ``(prior(c=0), prior(c=1))``.

    Examples:
        >>> import torch
        >>> margins = torch.tensor([-2.0, -1.0, -0.5, 1.0], requires_grad=True)
        >>> costs = torch.tensor([0.0, 0.0, 1.0, 1.0])
        >>> soft = smoothed_conservative_posterior(margins, costs, 0.0, xi=0.1, temperature=0.05)
        >>> round(soft.p_accept.item(), 3), round(soft.posterior.item(), 3)
        (0.75, 0.333)
        >>> soft.posterior.backward()
        >>> margins.grad.shape, bool(torch.isfinite(margins.grad).all())
        (torch.Size([4]), True)
    """
    check_margins_and_costs(margins, costs)
    if not margins.is_floating_point():
        raise TypeError(f"margins must be a floating-point tensor, got dtype {margins.dtype}")
    xi = check_real_number("xi", xi, minimum=0.0)
    temperature = check_real_number("temperature", temperature, minimum=0.0,
                                    minimum_inclusive=False)
    if isinstance(bias, torch.Tensor):
        if bias.numel() != 1:
            raise ValueError(f"bias must be a scalar, got a tensor of shape {tuple(bias.shape)}")
        if not bool(torch.isfinite(bias.detach()).all()):
            raise ValueError(f"bias must be finite for the smoothed posterior, got {bias.item()}")
        bias = bias.reshape(()).to(margins.dtype)
    else:
        bias = check_real_number("bias", bias)
    radius = math.sqrt(2.0) * xi
    unsafe = costs.detach().to(device=margins.device) == 1
    n_unsafe = int(unsafe.sum())
    n_safe = unsafe.shape[0] - n_unsafe
    p_safe, p_unsafe = resolve_prior(prior, n_safe, n_unsafe)

    shifted = (margins + bias) / temperature
    scaled_radius = radius / temperature
    log_accept = torch.nn.functional.logsigmoid(-shifted)
    log_plus = torch.nn.functional.logsigmoid(scaled_radius - shifted)
    log_minus = torch.nn.functional.logsigmoid(-scaled_radius - shifted)

    def log_mean(values: torch.Tensor, mask: torch.Tensor, count: int) -> torch.Tensor:
        return torch.logsumexp(values[mask], 0) - math.log(count)

    log_p_accept = torch.logsumexp(log_accept, 0) - math.log(unsafe.shape[0])
    log_p_plus_unsafe = log_mean(log_plus, unsafe, n_unsafe)
    log_p_minus_safe = log_mean(log_minus, ~unsafe, n_safe)
    log_p_minus_unsafe = log_mean(log_minus, unsafe, n_unsafe)
    log_numerator = log_p_plus_unsafe + math.log(p_unsafe)
    log_denominator = torch.logaddexp(
        log_p_minus_safe + math.log(p_safe), log_p_minus_unsafe + math.log(p_unsafe)
    )
    return SmoothedPosterior(
        posterior=torch.exp(log_numerator - log_denominator),
        p_accept=torch.exp(log_p_accept),
        p_plus_unsafe=torch.exp(log_p_plus_unsafe),
        p_minus_safe=torch.exp(log_p_minus_safe),
        p_minus_unsafe=torch.exp(log_p_minus_unsafe),
    )
