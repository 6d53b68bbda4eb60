"""Matrix-product FLOPs of a callable, and the machine's peak matrix-product rate (torch only).

Used by ``train_throughput.py`` on both sides (our step here, OSRL's in its own venv, which
imports this file by path), so both are counted by the same rule: every operator that
``torch.utils.flop_counter`` has a formula for (``mm``, ``addmm``, ``bmm``, ``baddbmm``,
convolutions, attention), forward and backward, as 2 FLOPs per multiply-add.

Examples:
    >>> import torch
    >>> a, b = torch.randn(8, 16), torch.randn(16, 4)
    >>> matmul_flops(lambda: a @ b)
    1024
"""
from __future__ import annotations

import time
from typing import Any, Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map
from torch.utils.flop_counter import flop_registry


def _shape(value: Any) -> Any:
    return value.shape if isinstance(value, torch.Tensor) else value


class _MatmulFlopCounter(TorchDispatchMode):
    """Sums ``flop_registry``'s formulas over every dispatched operator that has one (unlike
    ``FlopCounterMode``, no module tracking, which fails on tensordict parameter containers)."""

    def __init__(self) -> None:
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.flops += int(formula(*tree_map(_shape, args), **tree_map(_shape, kwargs),
                                      out_val=tree_map(_shape, out)))
        return out


def matmul_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of the matrix products of one call of ``fn`` (forward and backward)."""
    with _MatmulFlopCounter() as counter:
        fn()
    return counter.flops


def peak_matmul_gflop_s(threads: int, size: int = 1024, repeats: int = 10,
                        dtype: torch.dtype = torch.float32) -> float:
    """The best of ``repeats`` ``size``-cubed products in ``dtype``, in GFLOP/s, on
    ``threads``."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
        a @ b  # warm-up
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous)
    return 2 * size**3 / best / 1e9
