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


def evaluate(adapter: Any, policy: torch.nn.Module, seeds: tuple[int, ...] = (0, 1, 2, 3),
             indices: tuple[int, ...] = (0, 3, 6, 9, 12, 15)) -> tuple[float, float]:
    """Mean (policy loss, AFP loss) on fixed frames and fixed noise seeds.

    Diffusion/flow-matching losses swing with the sampled noise level far more than a few dozen steps
    move them, so "the loss fell" is judged on the same frames and the same noise before and after.
    """
    from afp.grounding import afp_loss, pool_mask_to_grid

    raw = raw_batch(adapter, policy, indices)
    masks = {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in adapter.camera_keys(policy)}
    batch = adapter.preprocess(policy, raw)
    acts, afps = [], []
    with torch.no_grad():
        for s in seeds:
            torch.manual_seed(s)
            out = adapter.forward(policy, batch)
            acts.append(float(out.action_loss))
            afps.append(afp_loss(out.attention, pool_mask_to_grid(masks, out.grid)).item())
    return sum(acts) / len(acts), sum(afps) / len(afps)
