"""The benchmarks' matrix-product FLOP counter against closed forms."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _matmul_flops import matmul_flops, peak_matmul_gflop_s  # noqa: E402


def test_linear_forward_and_backward_match_the_closed_form():
    torch.manual_seed(0)
    layer = torch.nn.Linear(16, 4)
    x = torch.randn(8, 16, requires_grad=True)
    forward = 2 * 8 * 16 * 4
    assert matmul_flops(lambda: layer(x)) == forward
    # backward: the input's gradient (8x4 @ 4x16) and the weight's (4x8 @ 8x16), one each
    assert matmul_flops(lambda: layer(x).sum().backward()) == 3 * forward


def test_batched_product_and_elementwise_ops():
    a, b = torch.randn(3, 5, 7), torch.randn(3, 7, 2)
    assert matmul_flops(lambda: torch.bmm(a, b)) == 2 * 3 * 5 * 7 * 2
    assert matmul_flops(lambda: (a * 2).relu().sum()) == 0


def test_peak_rate_is_positive_and_keeps_the_thread_count():
    before = torch.get_num_threads()
    assert peak_matmul_gflop_s(1, size=128, repeats=2) > 0
    assert peak_matmul_gflop_s(1, size=64, repeats=1, dtype=torch.bfloat16) > 0
    assert torch.get_num_threads() == before
