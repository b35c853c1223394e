"""Shared fixtures: a tiny built-in two-camera LeRobot v3 dataset with masks (built once per session)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 episodes x 12 frames, cameras top + wrist at 64 px, masks as a store *and* as features."""
    from afp.toydata import ToySpec, build_toy_dataset

    root = tmp_path_factory.mktemp("toy") / "toy-reach"
    return build_toy_dataset(root, ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))
