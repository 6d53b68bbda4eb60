"""A linear layer over the concatenation of several inputs, computed without concatenating."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torchrl_cpf.modules.reduced_precision_linear import (
    check_matmul_dtype,
    reduced_precision_linear,
)


class SplitInputLinear(nn.Module):
    """``Linear(cat(x_1, ..., x_k))`` written as ``sum_i x_i W_i^T + b``, with broadcasting.

    The first layer of a network on ``(observation, action)`` or ``(observation, latent)``
    pairs. Because each part has its own matrix, the parts may have different (broadcastable)
    batch shapes: with observations of shape ``[B, 1, D]`` and ``n`` candidate actions
    ``[B, n, A]`` the observation product is computed once per state instead of ``n`` times,
    which is what makes BCQ/BEAR's repeated next-state evaluations cheap. The values equal
    ``nn.Linear(sum(in_features), out_features)`` applied to the concatenation, and the
    initialisation follows ``nn.Linear`` with ``fan_in = sum(in_features)``.

    Args:
        in_features: the width of each input part, in order.
        out_features: output width.
        bias: whether to add a bias.
        matmul_dtype: optional reduced precision for the products (see
            :func:`~torchrl_cpf.modules.reduced_precision_linear.reduced_precision_linear`);
            the output is then in that dtype.

    Examples:
        >>> layer = SplitInputLinear((3, 2), 4)
        >>> obs, act = torch.randn(5, 1, 3), torch.randn(5, 7, 2)
        >>> layer(obs, act).shape
        torch.Size([5, 7, 4])
        >>> dense = layer.as_dense_linear()
        >>> x = torch.cat([obs.expand(5, 7, 3), act], -1)
        >>> bool(torch.allclose(layer(obs, act), dense(x), atol=1e-6))
        True
    """

    def __init__(
        self,
        in_features: Sequence[int],
        out_features: int,
        bias: bool = True,
        matmul_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        in_features = tuple(in_features)
        if not in_features or any(
            not isinstance(f, int) or isinstance(f, bool) or f <= 0 for f in in_features
        ):
            raise ValueError(f"in_features must be positive ints, got {in_features!r}")
        if not isinstance(out_features, int) or out_features <= 0:
            raise ValueError(f"out_features must be a positive int, got {out_features!r}")
        self.in_features = in_features
        self.out_features = out_features
        self.matmul_dtype = check_matmul_dtype(matmul_dtype)
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(out_features, f)) for f in in_features]
        )
        self.bias = nn.Parameter(torch.empty(out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialises like ``nn.Linear`` on the concatenated input."""
        bound = 1.0 / math.sqrt(sum(self.in_features))
        with torch.no_grad():
            for weight in self.weights:
                weight.uniform_(-bound, bound)
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def forward(self, *inputs: Tensor) -> Tensor:
        if len(inputs) != len(self.in_features):
            raise ValueError(
                f"expected {len(self.in_features)} inputs of widths {self.in_features}, "
                f"got {len(inputs)}"
            )
        parts = []
        for i, (x, weight) in enumerate(zip(inputs, self.weights)):
            if x.shape[-1] != weight.shape[1]:
                raise ValueError(
                    f"input {i} has width {x.shape[-1]}, expected {weight.shape[1]}"
                )
            bias = self.bias if i == 0 else None
            parts.append(reduced_precision_linear(x, weight, bias, self.matmul_dtype))
        # Accumulate in place into a part that already has the broadcast shape (a linear's
        # output is not saved for backward, so this is autograd-safe and saves a big buffer).
        shape = torch.broadcast_shapes(*(p.shape for p in parts))
        full = next((i for i, p in enumerate(parts) if p.shape == shape), None)
        if full is None:
            out = parts[0]
            for p in parts[1:]:
                out = out + p
            return out
        out = parts[full]
        for i, p in enumerate(parts):
            if i != full:
                out = out.add_(p)
        return out

    def as_dense_linear(self) -> nn.Linear:
        """An ``nn.Linear`` on the concatenated input with the same values (a copy)."""
        dense = nn.Linear(sum(self.in_features), self.out_features, bias=self.bias is not None)
        with torch.no_grad():
            dense.weight.copy_(torch.cat(list(self.weights), dim=1))
            if self.bias is not None:
                dense.bias.copy_(self.bias)
        return dense
