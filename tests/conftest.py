"""Fixtures shared by several test files."""
from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Small ops on a busy 2-core machine: one intra-op thread avoids oversubscription stalls.

    Use it in a whole file with ``pytestmark = pytest.mark.usefixtures("one_thread")``.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def on_threads(threads: int, function, *args):  # noqa: ANN001, ANN002, ANN201
    """``function(*args)`` with ``threads`` torch intra-op threads (the native kernels split
    their calls over as many), the previous count restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return function(*args)
    finally:
        torch.set_num_threads(previous)
