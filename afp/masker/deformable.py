"""Multi-scale deformable attention (Zhu et al., Deformable DETR) in pure PyTorch.

Each query looks at ``n_points`` learned locations per head and feature level around its reference
point and mixes the bilinearly sampled values with softmax weights. Sampling uses
``torch.nn.functional.grid_sample``, so the op runs (forward *and* backward) on CPU and GPU alike: the
reference masker's CPU fallback has no backward and trains only with a custom CUDA kernel.

Conventions: locations are normalised to [0, 1] per level with pixel centres at ``(i + 0.5) / W``
(``align_corners=False``); samples outside the map read zeros.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

Shapes = Sequence[tuple[int, int]]


def deformable_sample(
    value: torch.Tensor,
    shapes: Shapes,
    locations: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """The core op.

    Args:
        value: ``[B, S, M, Dh]``, the flattened levels (``S = sum(h * w)``) split into ``M`` heads.
        shapes: ``[(h, w), ...]`` of the ``L`` levels in the order they are flattened in ``value``.
        locations: ``[B, Q, M, L, P, 2]`` sampling points as (x, y) in [0, 1].
        weights: ``[B, Q, M, L, P]`` attention weights (softmax over L * P already applied).

    Returns:
        ``[B, Q, M * Dh]``.
    """
    b, s, m, dh = value.shape
    _, q, _, n_levels, n_points, _ = locations.shape
    if len(shapes) != n_levels:
        raise ValueError(f"{len(shapes)} level shapes for {n_levels} levels of sampling locations")
    if sum(h * w for h, w in shapes) != s:
        raise ValueError(f"level shapes {list(shapes)} cover {sum(h * w for h, w in shapes)} tokens, value has {s}")
    grids = 2.0 * locations - 1.0
    per_level = value.split([h * w for h, w in shapes], dim=1)
    attn = weights.transpose(1, 2).reshape(b * m, q, n_levels, n_points)
    out = None
    # Weight and sum each level as soon as it is sampled: stacking all levels first would materialise a
    # [B*M, Dh, Q, L*P] tensor (~130 MB for one 5-frame window at 224 px) only to reduce it again.
    for lvl, (h, w) in enumerate(shapes):
        v = per_level[lvl].permute(0, 2, 3, 1).reshape(b * m, dh, h, w)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(b * m, q, n_points, 2)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B*M, Dh, Q, P]
        part = torch.matmul(s.permute(0, 2, 1, 3), attn[:, :, lvl, :, None])[..., 0]  # [B*M, Q, Dh]
        out = part if out is None else out + part
    return out.view(b, m, q, dh).permute(0, 2, 1, 3).reshape(b, q, m * dh)


def deformable_sample_dense(
    value: torch.Tensor,
    shapes: Shapes,
    locations: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """The same op written as a dense weighted sum over every pixel (slow; a reference for tests).

    Bilinear interpolation with zero padding equals a sum over pixels of the tent kernel
    ``max(0, 1 - |x - j|) * max(0, 1 - |y - i|)`` at pixel-centre coordinates, which this builds
    explicitly instead of calling ``grid_sample``.
    """
    b, s, m, dh = value.shape
    _, q, _, n_levels, n_points, _ = locations.shape
    out = value.new_zeros(b, q, m, dh)
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        v = value[:, start : start + h * w]  # [B, hw, M, Dh]
        start += h * w
        x = locations[:, :, :, lvl, :, 0] * w - 0.5  # [B, Q, M, P]
        y = locations[:, :, :, lvl, :, 1] * h - 0.5
        jx = torch.arange(w, dtype=value.dtype, device=value.device)
        iy = torch.arange(h, dtype=value.dtype, device=value.device)
        kx = (1 - (x[..., None] - jx).abs()).clamp_min(0)  # [B, Q, M, P, w]
        ky = (1 - (y[..., None] - iy).abs()).clamp_min(0)  # [B, Q, M, P, h]
        kern = (ky[..., :, None] * kx[..., None, :]).flatten(-2)  # [B, Q, M, P, hw]
        kern = kern * weights[:, :, :, lvl, :, None]
        out = out + torch.einsum("bqmps,bsmd->bqmd", kern, v)
    return out.reshape(b, q, m * dh)


class MultiScaleDeformableAttention(nn.Module):
    """Deformable attention over ``n_levels`` feature maps with learned offsets and weights.

    Offsets start on a ring of directions (one per head, growing with the point index) and the weights
    start uniform, as in Deformable DETR, so the untrained layer already averages a neighbourhood.
    """

    def __init__(self, d_model: int, n_levels: int, n_heads: int, n_points: int) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True)[0]
        grid = grid.view(self.n_heads, 1, 1, 2).repeat(1, self.n_levels, self.n_points, 1)
        grid = grid * torch.arange(1, self.n_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        value: torch.Tensor,
        shapes: Shapes,
    ) -> torch.Tensor:
        """``query [B, Q, C]``, ``reference_points [B, Q, L, 2]`` in [0, 1], ``value [B, S, C]`` -> ``[B, Q, C]``."""
        b, nq, _ = query.shape
        if reference_points.shape[-2:] != (self.n_levels, 2):
            raise ValueError(f"reference_points must be [B, Q, {self.n_levels}, 2], got {tuple(reference_points.shape)}")
        v = self.value_proj(value).view(b, value.shape[1], self.n_heads, self.d_model // self.n_heads)
        offsets = self.sampling_offsets(query).view(b, nq, self.n_heads, self.n_levels, self.n_points, 2)
        attn = self.attention_weights(query).view(b, nq, self.n_heads, self.n_levels * self.n_points)
        attn = attn.softmax(-1).view(b, nq, self.n_heads, self.n_levels, self.n_points)
        # Offsets are in pixels of each level: divide by that level's (w, h).
        norm = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
        locations = reference_points[:, :, None, :, None, :] + offsets / norm[None, None, None, :, None, :]
        return self.output_proj(deformable_sample(v, shapes, locations, attn))
