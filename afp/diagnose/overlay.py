"""Attention and mask overlays on camera images (PNG grids, like the paper's Figure 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from afp.protocol import ViewGrid


def attention_to_image(att: torch.Tensor, view: ViewGrid, height: int, width: int) -> np.ndarray:
    """Map one view's token attention ``[rows * cols]`` back onto its camera image ``[H, W]`` in [0, 1].

    The grid covers the *fitted* image (resized and padded); we upsample onto that canvas, cut out the
    content region and resize it to the camera's size, so each token lands where its pixels came from.
    """
    grid = att.detach().float().reshape(1, 1, view.rows, view.cols)
    out_h, out_w, top, left, ch, cw = view.fit.fitted_box(height, width)
    canvas = F.interpolate(grid, size=(out_h, out_w), mode="nearest")
    content = canvas[..., top : top + ch, left : left + cw]
    img = F.interpolate(content, size=(height, width), mode="bilinear", align_corners=False)[0, 0]
    peak = float(img.max())
    return (img / peak).clamp(0, 1).numpy() if peak > 0 else np.zeros((height, width), np.float32)


def _heat(x: np.ndarray) -> np.ndarray:
    """A perceptual colour map (matplotlib's inferno) as RGB floats."""
    import matplotlib

    return matplotlib.colormaps["inferno"](x)[..., :3]


def blend(image: np.ndarray, heat: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """``image`` float [H, W, 3] in [0, 1]; ``heat`` [H, W] in [0, 1] -> overlay RGB."""
    return np.clip(image * (1 - alpha) + _heat(heat) * alpha, 0, 1)


def save_grid(rows: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str], col_labels: Sequence[str],
              out_png: Path, title: str = "") -> Path:
    """A labelled grid of RGB panels (rows x cols) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_r, n_c = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(n_r, n_c, figsize=(2.2 * n_c, 2.3 * n_r), squeeze=False)
    for i, row in enumerate(rows):
        for j in range(n_c):
            ax = axes[i][j]
            ax.axis("off")
            if j < len(row):
                ax.imshow(row[j], interpolation="nearest")
            if i == 0 and j < len(col_labels):
                ax.set_title(col_labels[j], fontsize=8)
        axes[i][0].text(-0.08, 0.5, row_labels[i], transform=axes[i][0].transAxes, rotation=90, va="center",
                        ha="right", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
