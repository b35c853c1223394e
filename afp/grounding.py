"""Masks onto the token grid, and the AFP grounding loss (paper Eq. for L_AFP).

Choices the paper leaves open are options here, with the paper's form as the default:
``reduction="sum"`` (squared L2 over tokens; the reference code uses the per-token mean, ``"mean"``),
the loss on the layer-averaged map (``per_layer=True`` computes it per layer, then averages), and a
non-detached normaliser. Samples whose pooled mask sums below ``eps`` (nothing relevant in view) or whose
attention sums to zero are left out and counted, so an empty mask never produces NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

import torch
import torch.nn.functional as F

from afp.errors import UserError
from afp.mask_store import short_camera_names
from afp.protocol import ImageFit, TokenGrid, ViewGrid

Reduction = Literal["sum", "mean"]


class MaskError(UserError, ValueError):
    """Masks given to the AFP loss have the wrong shape, dtype or range, or miss a camera."""


class MissingMaskError(MaskError, KeyError):
    """No mask was given for one of the policy's cameras."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def _area_matrix(n_in: int, n_out: int, *, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``[n_out, n_in]`` weights of exact area averaging from ``n_in`` pixels onto ``n_out`` cells.

    Cell ``i`` covers ``[i * n_in / n_out, (i + 1) * n_in / n_out)``; pixel ``y`` covers ``[y, y + 1)``.
    Works for any ratio (not only divisible sizes, where ``adaptive_avg_pool2d`` overlaps windows).
    """
    edges = torch.arange(n_out + 1, device=device, dtype=torch.float64) * (n_in / n_out)
    lo, hi = edges[:-1, None], edges[1:, None]
    y = torch.arange(n_in, device=device, dtype=torch.float64)[None, :]
    overlap = (torch.minimum(hi, y + 1) - torch.maximum(lo, y)).clamp(min=0)
    return (overlap / (hi - lo)).to(dtype)


def fit_mask(mask: torch.Tensor, fit: ImageFit) -> torch.Tensor:
    """Put ``[B, 1, H, W]`` masks through the policy's image fit (resize, then zero padding)."""
    h, w = mask.shape[-2:]
    out_h, out_w, top, left, ch, cw = fit.fitted_box(h, w)
    if (ch, cw) != (h, w):
        mode = "area" if ch <= h and cw <= w else "bilinear"
        kwargs = {} if mode == "area" else {"align_corners": False}
        mask = F.interpolate(mask, size=(ch, cw), mode=mode, **kwargs).clamp(0, 1)
    if (out_h, out_w) == (ch, cw):
        return mask
    canvas = mask.new_zeros(mask.shape[0], mask.shape[1], out_h, out_w)
    canvas[..., top : top + ch, left : left + cw] = mask
    return canvas


def pool_view(mask: torch.Tensor, view: ViewGrid) -> torch.Tensor:
    """``[B, 1, H, W]`` -> ``[B, rows * cols]``: fit as the images were, then exact area-average per cell."""
    fitted = fit_mask(mask, view.fit)[:, 0]
    h, w = fitted.shape[-2:]
    rows = _area_matrix(h, view.rows, device=fitted.device, dtype=fitted.dtype)
    cols = _area_matrix(w, view.cols, device=fitted.device, dtype=fitted.dtype)
    pooled = rows @ fitted @ cols.T  # [B, rows, cols]
    return pooled.reshape(pooled.shape[0], -1)


def _as_b1hw(m: torch.Tensor, camera: str) -> torch.Tensor:
    if not isinstance(m, torch.Tensor):
        m = torch.as_tensor(m)
    if m.dim() == 3:
        m = m.unsqueeze(1)
    if m.dim() != 4 or m.shape[1] != 1:
        raise MaskError(f"mask for camera {camera!r} must be [B, H, W] or [B, 1, H, W], got shape {tuple(m.shape)}")
    if not m.is_floating_point():
        raise MaskError(f"mask for camera {camera!r} must be a float tensor in [0, 1], got dtype {m.dtype}")
    if m.shape[-1] == 0 or m.shape[-2] == 0:
        raise MaskError(f"mask for camera {camera!r} is empty (shape {tuple(m.shape)})")
    if not torch.isfinite(m).all():
        raise MaskError(f"mask for camera {camera!r} contains NaN or inf")
    lo, hi = float(m.min()), float(m.max())
    if lo < -1e-6 or hi > 1 + 1e-6:
        raise MaskError(f"mask for camera {camera!r} must be in [0, 1], got values in [{lo:.4g}, {hi:.4g}]")
    return m.float().clamp(0, 1)


def pool_mask_to_grid(
    masks: Mapping[str, torch.Tensor] | Sequence[torch.Tensor] | torch.Tensor, grid: TokenGrid
) -> torch.Tensor:
    """Relevance masks at dataset resolution -> pooled weights ``w`` of shape ``[B, grid.n_tokens]``.

    ``masks`` is a mapping camera -> ``[B, H, W]`` (keys may be full dataset keys or short names), a
    sequence in view order, or a ``[B, V, H, W]`` tensor. Each mask goes through its view's fit (same
    resize and pad as the policy's images, pad cells get 0), is area-averaged onto ``rows x cols``, and
    the views are concatenated in grid order.
    """
    views = grid.views
    if isinstance(masks, torch.Tensor):
        if masks.dim() != 4 or masks.shape[1] != len(views):
            raise MaskError(
                f"a mask tensor must be [B, V={len(views)}, H, W] for cameras {grid.cameras}, got {tuple(masks.shape)}"
            )
        per_view = [masks[:, i] for i in range(len(views))]
    elif isinstance(masks, Mapping):
        given = short_camera_names(masks)
        wanted = short_camera_names(v.camera for v in views)
        by_short = {given[k]: v for k, v in masks.items()}
        per_view = []
        for v in views:
            m = masks.get(v.camera)
            if m is None:
                m = by_short.get(wanted[v.camera])
            if m is None:
                raise MissingMaskError(f"no mask for camera {v.camera!r}; masks given for {sorted(masks)}")
            per_view.append(m)
    else:
        per_view = list(masks)
        if len(per_view) != len(views):
            raise MaskError(f"got {len(per_view)} masks for {len(views)} views {grid.cameras}")
    pooled, batch = [], None
    for v, m in zip(views, per_view):
        m = _as_b1hw(m, v.camera)
        if batch is None:
            batch = m.shape[0]
        elif m.shape[0] != batch:
            raise MaskError(f"mask batch sizes differ across cameras ({batch} vs {m.shape[0]} for {v.camera!r})")
        pooled.append(pool_view(m, v))
    return torch.cat(pooled, dim=1)


@dataclass
class GroundingLoss:
    """The AFP loss and how many samples it used. Pass it (or ``.loss``) to :func:`afp.afp_backward`."""

    loss: torch.Tensor
    n_used: int
    n_empty_mask: int
    n_zero_attention: int

    def item(self) -> float:
        return float(self.loss.detach())

    def info(self) -> dict[str, float]:
        return {
            "afp_loss": self.item(),
            "afp_samples_used": self.n_used,
            "afp_samples_empty_mask": self.n_empty_mask,
            "afp_samples_zero_attention": self.n_zero_attention,
        }


def _per_sample(a: torch.Tensor, w: torch.Tensor, reduction: Reduction, detach_normaliser: bool) -> torch.Tensor:
    denom = a.sum(dim=-1, keepdim=True)
    if detach_normaliser:
        denom = denom.detach()
    a_n = a / denom
    w_n = w / w.sum(dim=-1, keepdim=True)
    sq = (a_n - w_n).pow(2)
    return sq.sum(dim=-1) if reduction == "sum" else sq.mean(dim=-1)


def afp_loss(
    attention: torch.Tensor,
    w: torch.Tensor,
    *,
    reduction: Reduction = "sum",
    per_layer: bool = False,
    eps: float = 0.01,
    detach_normaliser: bool = False,
) -> GroundingLoss:
    """L_AFP = mean_b || a_b / sum(a_b) - w_b / sum(w_b) ||^2 over samples with a non-empty mask.

    ``attention`` is a-bar ``[B, N]`` or per-layer ``[L, B, N]`` (then averaged over layers first, or
    with ``per_layer=True`` the loss is computed per layer and averaged). ``w`` is ``[B, N]`` from
    :func:`pool_mask_to_grid`. Samples with ``sum(w) < eps`` or ``sum(a) == 0`` are left out and counted;
    if none remain the loss is a zero tensor with no gradient.
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    if attention.dim() not in (2, 3):
        raise ValueError(f"attention must be [B, N] or [L, B, N], got shape {tuple(attention.shape)}")
    if w.dim() != 2:
        raise ValueError(f"w must be [B, N], got shape {tuple(w.shape)}")
    if attention.shape[-2:] != w.shape:
        raise ValueError(f"attention {tuple(attention.shape)} and w {tuple(w.shape)} disagree on [B, N]")
    if not torch.isfinite(w).all():
        raise ValueError("w contains NaN or inf")
    if (w < 0).any():
        raise ValueError("w must be non-negative")
    a_det = attention.detach()
    if not torch.isfinite(a_det).all():
        raise ValueError("attention contains NaN or inf (check the adapter's capture)")
    if (a_det < 0).any():
        raise ValueError("attention must be non-negative (softmax probabilities)")
    w = w.to(attention.device, attention.dtype)  # masks usually come from the CPU loader
    a_layers = attention if attention.dim() == 3 else attention.unsqueeze(0)
    empty_mask = w.sum(dim=-1) < eps
    zero_att = (a_layers.detach().sum(dim=-1) <= 0).any(dim=0) & ~empty_mask
    keep = ~(empty_mask | zero_att)
    n_used = int(keep.sum())
    info = dict(n_used=n_used, n_empty_mask=int(empty_mask.sum()), n_zero_attention=int(zero_att.sum()))
    if n_used == 0:
        return GroundingLoss(torch.zeros((), device=attention.device, dtype=attention.dtype), **info)
    wk = w[keep]
    if per_layer:
        losses = torch.stack([_per_sample(layer[keep], wk, reduction, detach_normaliser) for layer in a_layers])
        loss = losses.mean(dim=0).mean()
    else:
        loss = _per_sample(a_layers.mean(dim=0)[keep], wk, reduction, detach_normaliser).mean()
    return GroundingLoss(loss, **info)
