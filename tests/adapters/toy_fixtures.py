"""The toy dataset and batches every adapter test family uses (one copy per seed and test process).

tests/adapters has no __init__, so pytest puts this folder on sys.path and the fixture modules of each
family (``vla_fixtures`` for SmolVLA/pi0.5, ``family_fixtures`` for OpenVLA/FastWAM/Motus) import it.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest
import torch
from torch_threads import one_torch_thread


@functools.lru_cache(maxsize=None)
def toy_dataset_for(seed: int) -> Path:
    """afp's toy dataset (two 48x48 cameras, masks as features and as a store), removed at exit."""
    from afp.toydata import ToySpec, build_toy_dataset

    root = Path(tempfile.mkdtemp(prefix=f"afp-adapter-toy-{seed}-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    return build_toy_dataset(root / "toy", ToySpec(episodes=2, frames=8, size=48, seed=seed))


@functools.lru_cache(maxsize=None)
def toy_meta_for(seed: int) -> Any:
    from afp.data import load_metadata

    return load_metadata(str(toy_dataset_for(seed)))


def raw_batch_for(seed: int, adapter: Any, policy: torch.nn.Module, indices: tuple[int, ...]) -> dict[str, Any]:
    """A collated raw batch (images in [0, 1], masks, task strings) as the afp trainer builds it."""
    from torch.utils.data import default_collate

    from afp.data import MaskedLeRobotDataset

    ds = MaskedLeRobotDataset(str(toy_dataset_for(seed)), cameras=adapter.camera_keys(policy),
                              delta_timestamps=adapter.delta_timestamps(policy, toy_meta_for(seed)), masks="feature")
    return default_collate([ds[i] for i in indices])


class SeededToy:
    """The toy dataset, its metadata and raw batches of one seed, as a test family's module-level helpers
    (``toy_dataset, toy_meta, raw_batch = SeededToy(seed).helpers()``)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def toy_dataset(self) -> Path:
        return toy_dataset_for(self.seed)

    def toy_meta(self) -> Any:
        return toy_meta_for(self.seed)

    def raw_batch(self, adapter: Any, policy: torch.nn.Module, indices: tuple[int, ...] = (0, 5, 9)) -> dict[str, Any]:
        """A collated raw batch (images in [0, 1], masks, task strings) as the afp trainer builds it."""
        return raw_batch_for(self.seed, adapter, policy, indices)

    def helpers(self) -> tuple[Callable[[], Path], Callable[[], Any], Callable[..., dict[str, Any]]]:
        return self.toy_dataset, self.toy_meta, self.raw_batch


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny models run fastest on one intra-op thread; on a loaded 2-core box, two threads spin-wait and
    can be 100x slower. Restored afterwards so other tests keep their setting."""
    with one_torch_thread():
        yield
