"""Attention sinks: image tokens a policy attends to whatever the image shows (beyond the paper).

A sink is found by showing the policy *blank* frames (every camera one flat grey, the robot state of
real frames) and reading its image-token attention: a content-free image has nothing to look at, so a
token that still draws more than ``threshold`` times the uniform share is where the policy parks
attention. The sink-aware target leaves those tokens out of both the attention and the mask before
each is normalised (``afp.exclude_tokens``), so L_AFP neither rewards nor punishes the parking spot and
grounds the rest of the distribution.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.data import default_collate

from afp.constants import mask_feature_key


def blank_attention(adapter: Any, policy: torch.nn.Module, dataset: str, *, frames: int = 8, grey: float = 0.5) -> torch.Tensor:
    """Mean image-token attention ``[N]`` of ``policy`` on ``frames`` blank copies of the dataset's frames."""
    from afp.data import MaskedLeRobotDataset, load_metadata

    meta = load_metadata(dataset)
    cams = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(dataset, cameras=cams, delta_timestamps=adapter.delta_timestamps(policy, meta), masks="none",
                              require_masks=False)
    step = max(1, len(ds) // frames)
    raw = default_collate([ds[i] for i in range(0, len(ds), step)][:frames])
    for c in cams:
        raw[c] = torch.full_like(raw[c], grey)
        raw.pop(mask_feature_key(c), None)
    policy.eval()
    with torch.no_grad():
        out = adapter.forward(policy, adapter.preprocess(policy, dict(raw)), capture=True)
    return out.attention.detach().float().mean(dim=0).cpu()


def sink_tokens(attention: torch.Tensor, threshold: float = 2.0) -> list[int]:
    """Tokens whose share of the image attention exceeds ``threshold`` x the uniform share ``1/N``."""
    a = attention / attention.sum().clamp_min(1e-12)
    return [int(i) for i in torch.nonzero(a > threshold / a.numel()).flatten()]
