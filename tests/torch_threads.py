"""One torch intra-op thread for tiny models on shared CPUs, restored afterwards (one implementation for all tests).

Tiny models run fastest on one thread: on a loaded 2-core box oneDNN's thread barriers make two-thread steps many
times slower when the other core is busy. Workers of a multi-process evaluation run one thread too, so a serial run
with one thread agrees with them to the last float bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the body with ``torch.set_num_threads(1)``; the previous count is restored on the way out."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Autouse in every module (or conftest's folder) that imports it."""
    with one_torch_thread():
        yield
