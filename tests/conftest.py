"""Shared fixtures: a tiny built-in two-camera LeRobot v3 dataset with masks (built once per session)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

try:  # hypothesis profiles: "ci" (default, fast), "long" (10,000 cases per property; see docs/reliability.md)
    from hypothesis import HealthCheck, settings

    settings.register_profile("ci", max_examples=25, deadline=None)
    settings.register_profile("long", max_examples=10_000, deadline=None,
                              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    settings.load_profile(os.environ.get("AFP_HYPOTHESIS_PROFILE", "ci"))  # or: pytest --hypothesis-profile=long
except ImportError:  # hypothesis is a dev extra
    pass


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 episodes x 12 frames, cameras top + wrist at 64 px, masks as a store *and* as features."""
    from afp.toydata import ToySpec, build_toy_dataset

    root = tmp_path_factory.mktemp("toy") / "toy-reach"
    return build_toy_dataset(root, ToySpec(episodes=4, frames=12, size=64, seed=0, masks="both"))
