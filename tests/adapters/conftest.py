from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="session")
def act_setup(tmp_path_factory):
    """A tiny ACT (first-party since the adapter house) built through the registry on afp's built-in two-camera dataset, and one batch."""
    from torch.utils.data import default_collate

    import afp
    from afp.data import MaskedLeRobotDataset, load_metadata
    from afp.toydata import ToySpec, build_toy_dataset

    root = build_toy_dataset(tmp_path_factory.mktemp("act") / "toy", ToySpec(episodes=2, frames=8, size=64))
    adapter = afp.get_adapter("act")
    meta = load_metadata(str(root))
    torch.manual_seed(0)
    policy = adapter.build_policy(meta, {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1,
                                         "n_decoder_layers": 2, "chunk_size": 4, "n_action_steps": 4})
    ds = MaskedLeRobotDataset(str(root), cameras=adapter.camera_keys(policy),
                              delta_timestamps=adapter.delta_timestamps(policy, meta))
    raw = default_collate([ds[i] for i in range(4)])
    return adapter, policy, raw, root
