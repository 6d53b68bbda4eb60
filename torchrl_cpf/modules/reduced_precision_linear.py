"""A linear map whose matrix product may run in a reduced precision (e.g. bfloat16)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

_ALLOWED_MATMUL_DTYPES = (None, torch.float32, torch.bfloat16, torch.float16)


def check_matmul_dtype(matmul_dtype: torch.dtype | None) -> torch.dtype | None:
    """Validates a ``matmul_dtype`` argument and returns it.

    Examples:
        >>> check_matmul_dtype(torch.bfloat16)
        torch.bfloat16
        >>> check_matmul_dtype(None) is None
        True
    """
    if matmul_dtype not in _ALLOWED_MATMUL_DTYPES:
        raise ValueError(
            f"matmul_dtype must be one of {_ALLOWED_MATMUL_DTYPES}, got {matmul_dtype!r}"
        )
    return matmul_dtype


def reduced_precision_linear(
    input: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    matmul_dtype: torch.dtype | None = None,
) -> Tensor:
    """``F.linear(input, weight, bias)`` computed in ``matmul_dtype``.

    With ``matmul_dtype=None`` this is exactly ``F.linear``. Otherwise the input, weight and
    bias are cast to ``matmul_dtype`` (the parameters stay float32; their gradients flow back
    through the cast in float32) and the result is returned in ``matmul_dtype``: the caller
    decides when to go back to float32 (the networks of this package keep their output layer
    in float32, so values such as Q estimates keep full precision).

    Examples:
        >>> x, w, b = torch.randn(4, 3), torch.randn(5, 3), torch.randn(5)
        >>> torch.equal(reduced_precision_linear(x, w, b), torch.nn.functional.linear(x, w, b))
        True
        >>> y = reduced_precision_linear(x, w, b, torch.bfloat16)
        >>> y.dtype, bool(torch.allclose(y.float(), x @ w.T + b, atol=0.1))
        (torch.bfloat16, True)
    """
    if matmul_dtype is None or input.dtype == matmul_dtype == weight.dtype:
        return F.linear(input, weight, bias)
    return F.linear(
        input.to(matmul_dtype),
        weight.to(matmul_dtype),
        None if bias is None else bias.to(matmul_dtype),
    )
