"""Normalised 2-D sine position embedding (DETR), one per feature level.

Coordinates are normalised to [0, 2*pi] per map, so every level and every input size shares the same
frequency range and the encoder sees where a token sits in the frame, not how big the frame was.
"""

from __future__ import annotations

import math

import torch


def sine_position_embedding(h: int, w: int, dim: int, *, temperature: float = 10000.0,
                            device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``[dim, h, w]``: half the channels encode y, half x, each as interleaved sin/cos."""
    if dim % 4:
        raise ValueError(f"sine position embedding needs dim divisible by 4, got {dim}")
    npf = dim // 2
    eps = 1e-6
    y = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / (h + eps) * 2 * math.pi
    x = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / (w + eps) * 2 * math.pi
    dim_t = torch.arange(npf, device=device, dtype=torch.float32)
    dim_t = temperature ** (2 * (dim_t // 2) / npf)
    py = y[:, None] / dim_t  # [h, npf]
    px = x[:, None] / dim_t  # [w, npf]
    py = torch.stack([py[:, 0::2].sin(), py[:, 1::2].cos()], dim=2).flatten(1)
    px = torch.stack([px[:, 0::2].sin(), px[:, 1::2].cos()], dim=2).flatten(1)
    pos = torch.cat([py[:, None, :].expand(h, w, npf), px[None, :, :].expand(h, w, npf)], dim=2)
    return pos.permute(2, 0, 1).to(dtype)
