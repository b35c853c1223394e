"""Shared helpers for the SmolVLA / pi0.5 adapter tests: one tiny two-camera dataset per test process.

Imported by the test modules (tests/adapters has no __init__, so pytest puts this folder on sys.path).
The dataset is afp's own toy dataset (two 48x48 cameras, masks as features and as a store), written
once into a temporary folder that is removed at exit.
"""

from __future__ import annotations

import atexit
import functools
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest
import torch

CAMERAS = ("observation.images.top", "observation.images.wrist")


@functools.lru_cache(maxsize=1)
def toy_dataset() -> Path:
    from afp.toydata import ToySpec, build_toy_dataset

    root = Path(tempfile.mkdtemp(prefix="afp-vla-toy-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    return build_toy_dataset(root / "toy", ToySpec(episodes=2, frames=8, size=48, seed=3))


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


def masks_of(raw: dict[str, Any], cameras: list[str]) -> dict[str, torch.Tensor]:
    return {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in cameras}


def reference_probs(q: torch.Tensor, k: torch.Tensor, allowed: torch.Tensor | None, additive: torch.Tensor | None,
                    scale: float) -> torch.Tensor:
    """Full attention probabilities in float64 from ``q [B,H,L,d]``, ``k [B,Hk,S,d]`` (GQA by repeat_interleave)."""
    q64, k64 = q.double(), k.double().repeat_interleave(q.shape[1] // k.shape[1], dim=1)
    scores = q64 @ k64.transpose(-1, -2) * scale
    if additive is not None:
        scores = scores + additive.double()
    if allowed is not None:
        scores = scores.masked_fill(~allowed, -math.inf)
    return torch.softmax(scores, dim=-1)


def image_columns(n_per_camera: int, n_cameras: int, gap: int = 0, lead: int = 0) -> torch.Tensor:
    """Key positions of consecutive cameras' image tokens (``lead`` tokens before, ``gap`` after each)."""
    cols = [torch.arange(n_per_camera) + i * (lead + n_per_camera + gap) + lead for i in range(n_cameras)]
    return torch.cat(cols)


@pytest.fixture(autouse=False)
def one_thread():
    """Tiny models run fastest on one intra-op thread; on a loaded 2-core CI box, two threads spin-wait and
    can be 100x slower. Restored afterwards so other tests keep their setting."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
