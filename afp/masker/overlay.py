"""Overlay strips and animations of predicted masks on their frames (``afp masks show``).

The mask tints the frame red with opacity proportional to the relevance, so graded masks stay graded
in the picture; one row per camera, ``n`` evenly spaced frames per row. The animation (GIF) shows
every frame of the episode side by side across cameras.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from afp.mask_store import MaskStore, camera_short_name
from afp.masker.sources import episode_bounds, open_lerobot

TINT = np.array([255, 40, 40], np.float32)


def overlay(image: torch.Tensor, mask: torch.Tensor, strength: float = 0.6) -> np.ndarray:
    """``image [3, H, W]`` in [0, 1], ``mask [h, w]`` in [0, 1] -> ``[H, W, 3]`` uint8."""
    img = image.permute(1, 2, 0).clamp(0, 1).numpy() * 255.0
    if tuple(mask.shape) != tuple(img.shape[:2]):
        mask = torch.nn.functional.interpolate(mask[None, None].float(), size=img.shape[:2], mode="bilinear",
                                               align_corners=False)[0, 0]
    a = mask.clamp(0, 1).numpy()[..., None] * strength
    return (img * (1 - a) + TINT * a).round().astype(np.uint8)


def show_episode(store_path: str | Path, dataset_root: str | Path, episode: int, out: str | Path, *,
                 n: int = 8, gif: bool = True, repo_id: str | None = None) -> list[Path]:
    """Write ``out`` (PNG strip) and, with ``gif``, ``out`` with suffix ``.gif``; returns the written paths."""
    from PIL import Image

    store = MaskStore(store_path)
    ds = open_lerobot(dataset_root, repo_id)
    bounds = {b[0]: b for b in episode_bounds(ds)}
    if episode not in bounds:
        raise ValueError(f"episode {episode} is not in {dataset_root} (episodes 0..{len(bounds) - 1})")
    masks = store.read_episode(episode)
    _, start, stop, _ = bounds[episode]
    cams = [k for k in ds.meta.camera_keys if camera_short_name(k) in masks]
    if not cams:
        raise ValueError(f"store {store_path} has no masks for the cameras of {dataset_root}")
    length = stop - start
    pick = sorted({round(i * (length - 1) / max(n - 1, 1)) for i in range(min(n, length))})
    items = {i: ds[start + i] for i in range(length)} if gif else {i: ds[start + i] for i in pick}
    rows = []
    for k in cams:
        m = masks[camera_short_name(k)]
        rows.append(np.concatenate([overlay(items[i][k], m[i]) for i in pick], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    written = [out]
    if gif:
        frames = []
        for i in range(length):
            tiles = [overlay(items[i][k], masks[camera_short_name(k)][i]) for k in cams]
            h = max(t.shape[0] for t in tiles)
            tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
            frames.append(Image.fromarray(np.concatenate(tiles, axis=1)))
        g = out.with_suffix(".gif")
        frames[0].save(g, save_all=True, append_images=frames[1:], duration=max(20, int(1000 / ds.fps)), loop=0)
        written.append(g)
    return written
