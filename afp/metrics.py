"""Grounding metrics: Soft-IoU and EMD between a policy's image attention and a relevance mask.

- ``soft_iou(X, Y) = sum(X * Y) / sum(X + Y - X * Y)``. Attention is rescaled to [0, 1] by dividing
  by its per-sample maximum (``rescale="max"``; ``"minmax"`` and ``"none"`` are options), so the score
  measures *where* the policy looks, not how peaked it is. Masks must already be in [0, 1].
- ``emd``: the exact 1-Wasserstein distance between the two maps, each normalised to sum 1, on the token
  grid with Euclidean ground distance in token-cell units, solved by POT's network simplex (exact, not
  a home-made or entropic approximation). With several camera views, EMD is computed per view (distance
  between cells of different cameras has no meaning) and averaged over views whose mask is not empty.
Both return one value per sample; a sample with nothing to compare (empty mask) gives NaN for EMD and
0 for Soft-IoU, and callers (``afp diagnose``) leave such samples out.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from afp.protocol import TokenGrid

Rescale = Literal["max", "minmax", "none"]


def _rescale(x: torch.Tensor, how: Rescale) -> torch.Tensor:
    if how == "none":
        return x
    lo = x.amin(dim=-1, keepdim=True) if how == "minmax" else torch.zeros_like(x[..., :1])
    hi = x.amax(dim=-1, keepdim=True)
    span = hi - lo
    return torch.where(span > 0, (x - lo) / span.clamp_min(1e-12), torch.zeros_like(x))


def _check_pair(attention: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    attention, mask = torch.as_tensor(attention), torch.as_tensor(mask)
    if attention.shape != mask.shape:
        raise ValueError(f"attention {tuple(attention.shape)} and mask {tuple(mask.shape)} must have the same shape")
    if attention.dim() == 0 or attention.shape[-1] == 0:
        raise ValueError(f"expected [..., N] with N > 0, got shape {tuple(attention.shape)}")
    for name, t in (("attention", attention), ("mask", mask)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} contains NaN or inf")
        if (t < 0).any():
            raise ValueError(f"{name} must be non-negative")
    return attention.double(), mask.double()


def soft_iou(attention: torch.Tensor, mask: torch.Tensor, *, rescale: Rescale = "max") -> torch.Tensor:
    """Soft-IoU per sample over the last dimension; ``[..., N]`` -> ``[...]`` (float64)."""
    x, y = _check_pair(attention, mask)
    if (y > 1 + 1e-6).any():
        raise ValueError("mask values must be in [0, 1]")
    x = _rescale(x, rescale)
    if rescale == "none" and (x > 1 + 1e-6).any():
        raise ValueError("with rescale='none' attention must already be in [0, 1]")
    inter = (x * y).sum(-1)
    union = (x + y - x * y).sum(-1)
    return torch.where(union > 0, inter / union.clamp_min(1e-300), torch.zeros_like(union))


def _cell_distances(rows: int, cols: int) -> np.ndarray:
    r, c = np.divmod(np.arange(rows * cols), cols)
    pts = np.stack([r, c], axis=1).astype(np.float64)
    return np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))


def emd(attention: torch.Tensor, mask: torch.Tensor, grid: TokenGrid | tuple[int, int]) -> torch.Tensor:
    """Exact 1-Wasserstein per sample between attention and mask on the token grid, ``[B, N]`` -> ``[B]``."""
    import ot  # POT: exact network-simplex solver

    x, y = _check_pair(attention, mask)
    if x.dim() == 1:
        x, y = x[None], y[None]
    if x.dim() != 2:
        raise ValueError(f"emd expects [B, N], got shape {tuple(x.shape)}")
    if isinstance(grid, tuple):
        shapes = [(int(grid[0]), int(grid[1]))]
    else:
        shapes = [(v.rows, v.cols) for v in grid.views]
    n = sum(r * c for r, c in shapes)
    if x.shape[1] != n:
        raise ValueError(f"attention has {x.shape[1]} tokens but the grid has {n} ({shapes})")
    out = np.full(x.shape[0], np.nan)
    costs = [_cell_distances(r, c) for r, c in shapes]
    xs, ys = x.cpu().numpy(), y.cpu().numpy()
    for b in range(x.shape[0]):
        vals, start = [], 0
        for (r, c), cost in zip(shapes, costs):
            a, m = xs[b, start : start + r * c], ys[b, start : start + r * c]
            start += r * c
            if m.sum() <= 0 or a.sum() <= 0:
                continue
            vals.append(float(ot.emd2(a / a.sum(), m / m.sum(), cost)))
        if vals:
            out[b] = float(np.mean(vals))
    return torch.from_numpy(out)
