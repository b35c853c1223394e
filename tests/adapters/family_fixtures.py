"""Shared helpers for the OpenVLA / FastWAM / Motus adapter tests.

Imported by those test modules (tests/adapters has no __init__, so pytest puts this folder on sys.path).
One small afp toy dataset (two 48x48 cameras, masks as features and as a store) is written per test
process into a temporary folder that is removed at exit.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import pytest
import torch


@functools.lru_cache(maxsize=1)
def toy_dataset() -> Path:
    from afp.toydata import ToySpec, build_toy_dataset

    root = Path(tempfile.mkdtemp(prefix="afp-family-toy-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    return build_toy_dataset(root / "toy", ToySpec(episodes=2, frames=8, size=48, seed=5))


@functools.lru_cache(maxsize=1)
def toy_meta() -> Any:
    from afp.data import load_metadata

    return load_metadata(str(toy_dataset()))


def raw_batch(adapter: Any, policy: torch.nn.Module, indices: tuple[int, ...] = (0, 5, 9)) -> dict[str, Any]:
    """A collated raw batch (images in [0, 1], masks, task strings) as the afp trainer builds it."""
    from torch.utils.data import default_collate

    from afp.data import MaskedLeRobotDataset

    ds = MaskedLeRobotDataset(str(toy_dataset()), cameras=adapter.camera_keys(policy),
                              delta_timestamps=adapter.delta_timestamps(policy, toy_meta()), masks="feature")
    return default_collate([ds[i] for i in indices])


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny models run faster on one thread (and do not fight other processes for the two cores)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
