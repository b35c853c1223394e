"""Mask head: an FPN over the encoder memory down to stride 2, scored against the queries.

s16 -> s8 -> s4 (each stage: VMFormer's feature temporal update, then 3x3 conv + GroupNorm + ReLU,
upsample, add the next encoder level), then the backbone's s2 map projected to the same width joins
for edge detail. A final 1x1 conv gives ``D_t`` (no activation, so scores can be negative as well as
positive); the score of query ``i`` at pixel ``u`` is ``q_i . D_t(u)`` (paper Eq. for ``s_{t,i}``).

``fine_dim`` (default: ``d``) narrows the s4 stage's output and the s2 stage: at width 256 those two
3x3 convs cost ~9 of the reference masker's ~15 GMACs per 224 px frame, most of its CPU time. The
final 1x1 conv maps back to ``d`` so ``D_t`` still has the queries' width.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from afp.masker.temporal import FeatureTemporal


def conv_gn_relu(cin: int, cout: int, k: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class MaskHead(nn.Module):
    STAGES = ("s16", "s8", "s4", "s2")

    def __init__(self, d: int, s2_channels: int, gn_groups: int, feature_temporal: bool, fine_dim: int | None = None) -> None:
        super().__init__()
        f = fine_dim or d
        self.s2_proj = nn.Sequential(nn.Conv2d(s2_channels, f, 1, bias=False), nn.GroupNorm(gn_groups, f))
        widths = {"s16": (d, d), "s8": (d, d), "s4": (d, f), "s2": (f, f)}  # (input, output) channels
        self.convs = nn.ModuleDict({s: conv_gn_relu(i, o, 3, gn_groups) for s, (i, o) in widths.items()})
        self.temporal = nn.ModuleDict({s: FeatureTemporal(widths[s][0]) for s in self.STAGES}) if feature_temporal else None
        self.mask_features = nn.Conv2d(f, d, 1)

    def _stage(self, name: str, x: torch.Tensor, num_frames: int) -> torch.Tensor:
        if self.temporal is not None:
            x = self.temporal[name](x, num_frames)
        return self.convs[name](x)

    def forward(self, memory_maps: Sequence[torch.Tensor], s2: torch.Tensor, num_frames: int) -> torch.Tensor:
        """``memory_maps`` = encoded (s4, s8, s16) maps ``[N, d, h, w]``; ``s2`` backbone map -> ``D [N, d, H/2, W/2]``."""
        m4, m8, m16 = memory_maps
        x = self._stage("s16", m16, num_frames)
        for name, skip in (("s8", m8), ("s4", m4), ("s2", self.s2_proj(s2))):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False) + skip
            x = self._stage(name, x, num_frames)
        return self.mask_features(x)


def query_scores(queries: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """``queries [N, Nq, C]`` . ``features [N, C, H, W]`` -> ``[N, Nq, H, W]`` scores (logits)."""
    return torch.einsum("nqc,nchw->nqhw", queries, features)
