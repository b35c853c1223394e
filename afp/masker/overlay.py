"""Overlay strips and animations of predicted masks on their frames (``afp masks show``).

Irrelevant regions are dimmed and relevant ones tinted cyan, both in proportion to the relevance, so
graded masks stay graded in the picture (a colour tint alone is lost on objects of that colour); one row per camera, ``n`` evenly spaced frames per row. The animation (GIF) shows
every frame of the episode side by side across cameras.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from afp.atomic import atomic_write_with
from afp.constants import camera_short_name
from afp.mask_store import MaskStore
from afp.masker.sources import DataSourceError, episode_bounds, open_lerobot, read_frame

TINT = np.array([0, 230, 255], np.float32)


def overlay(image: torch.Tensor, mask: torch.Tensor, strength: float = 0.35, dim: float = 0.35) -> np.ndarray:
    """``image [3, H, W]`` in [0, 1], ``mask [h, w]`` in [0, 1] -> ``[H, W, 3]`` uint8."""
    img = image.permute(1, 2, 0).clamp(0, 1).numpy() * 255.0
    if tuple(mask.shape) != tuple(img.shape[:2]):
        mask = torch.nn.functional.interpolate(mask[None, None].float(), size=img.shape[:2], mode="bilinear",
                                               align_corners=False)[0, 0]
    m = mask.clamp(0, 1).numpy()[..., None]
    lit = img * (dim + (1 - dim) * m)
    a = m * strength
    return (lit * (1 - a) + TINT * a).clip(0, 255).round().astype(np.uint8)


def _upscale(arr: np.ndarray, factor: int) -> np.ndarray:
    return arr if factor == 1 else arr.repeat(factor, axis=0).repeat(factor, axis=1)


def show_episode(store_path: str | Path, dataset_root: str | Path, episode: int, out: str | Path, *,
                 n: int = 8, gif: bool = True, repo_id: str | None = None, min_height: int = 128) -> list[Path]:
    """Write ``out`` (PNG strip) and, with ``gif``, ``out`` with suffix ``.gif``; returns the written paths.

    Small camera images (simulation renders are often 64-128 px) are enlarged by an integer factor
    (nearest neighbour, so pixels stay honest) until a frame is at least ``min_height`` tall.
    """
    from PIL import Image

    store = MaskStore(store_path)
    ds = open_lerobot(dataset_root, repo_id)
    bounds = {b[0]: b for b in episode_bounds(ds)}
    if episode not in bounds:
        raise DataSourceError(f"episode {episode} is not in {dataset_root} (episodes 0..{len(bounds) - 1})")
    masks = store.read_episode(episode)
    _, start, stop, _ = bounds[episode]
    cams = [k for k in ds.meta.camera_keys if camera_short_name(k) in masks]
    if not cams:
        raise DataSourceError(f"store {store_path} has no masks for the cameras of {dataset_root}")
    length = stop - start
    pick = sorted({round(i * (length - 1) / max(n - 1, 1)) for i in range(min(n, length))})
    items = {i: read_frame(ds, start + i) for i in (range(length) if gif else pick)}
    frame_h = min(int(items[pick[0]][k].shape[-2]) for k in cams)
    factor = max(1, -(-min_height // frame_h))
    rows = []
    for k in cams:
        m = masks[camera_short_name(k)]
        rows.append(np.concatenate([overlay(items[i][k], m[i]) for i in pick], axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    out = Path(out)
    strip = Image.fromarray(_upscale(np.concatenate(rows, axis=0), factor))
    atomic_write_with(out, lambda tmp: strip.save(tmp, format="PNG"))
    written = [out]
    if gif:
        frames = []
        for i in range(length):
            tiles = [overlay(items[i][k], masks[camera_short_name(k)][i]) for k in cams]
            h = max(t.shape[0] for t in tiles)
            tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
            frames.append(Image.fromarray(_upscale(np.concatenate(tiles, axis=1), factor)))
        g = out.with_suffix(".gif")
        atomic_write_with(g, lambda tmp: frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                                                         duration=max(20, int(1000 / ds.fps)), loop=0))
        written.append(g)
    return written
