"""Synthetic episodes with known masks: what the browser test and the quality benchmark run on.

A coloured disk moves over a textured background while a distractor square drifts the other way and a
grey bar sweeps across, occluding the disk for part of the episode. The ground-truth relevance mask is
the *visible* part of the disk (the occluder is in front of it), anti-aliased at the edge so it is a
continuous alpha like the ones the tool produces. Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image


@dataclass(frozen=True)
class SyntheticEpisode:
    frames: np.ndarray  # [T, H, W, 3] uint8
    masks: np.ndarray  # [T, H, W] float32 in [0, 1]: the visible target disk
    centers: np.ndarray  # [T, 2] (x, y) of the disk centre


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A smooth, low-contrast multi-scale noise background (a table top), so flow has texture to lock on."""
    out = np.zeros((h, w, 3), np.float32)
    for scale, amp in ((4, 40.0), (8, 25.0), (16, 12.0)):
        small = rng.normal(0.0, 1.0, (h // scale + 2, w // scale + 2, 3)).astype(np.float32)
        up = np.asarray(Image.fromarray(((small - small.min()) / np.ptp(small) * 255).astype(np.uint8)).resize(
            (w + 2 * scale, h + 2 * scale), Image.BICUBIC), np.float32)[:h, :w] / 255.0 - 0.5
        out += amp * up
    base = np.array([150.0, 135.0, 110.0], np.float32)
    return np.clip(base + out, 0, 255)


def _disk_alpha(h: int, w: int, cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.sqrt((xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2)
    return np.clip(r - d + 0.5, 0.0, 1.0)


def make_episode(
    n_frames: int = 24, size: tuple[int, int] = (96, 128), *, seed: int = 0, occluder: bool = True,
    distractor: bool = True, vary: bool = False,
) -> SyntheticEpisode:
    """Build one episode. ``size`` is (H, W).

    With ``vary=False`` (tests) the layout is fixed and only the texture depends on ``seed``; with
    ``vary=True`` (the benchmark) the seed also draws the disk's colour, size, path and speed, the
    distractor's colour and path, and the occluder's width and direction (it always crosses the disk).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    h, w = size
    rng = np.random.default_rng(seed)
    bg = _texture(rng, h, w)
    r = 0.16 * min(h, w)
    color = np.array([220.0, 40.0, 40.0], np.float32)
    x0, x1, y0, wobble = 0.25, 0.75, 0.5, 0.12
    sq_color, sq_x0, sq_x1, sq_y = (40.0, 70.0, 210.0), 0.8, 0.3, 0.2
    bar_from, bar_to, bar_half = 0.95, 0.25, 0.05
    if vary:
        from colorsys import hsv_to_rgb

        color = np.array(hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.6, 1), rng.uniform(0.7, 1)), np.float32) * 255
        sq_color = tuple(float(c) * 255 for c in hsv_to_rgb(rng.uniform(0, 1), 0.8, 0.8))
        r = rng.uniform(0.12, 0.2) * min(h, w)
        if rng.random() < 0.5:
            x0, x1 = x1, x0
        x0, x1 = x0 + rng.uniform(-0.08, 0.08), x1 + rng.uniform(-0.08, 0.08)
        y0, wobble = rng.uniform(0.4, 0.65), rng.uniform(0.0, 0.15)
        sq_x0, sq_x1, sq_y = rng.uniform(0.6, 0.9), rng.uniform(0.1, 0.4), rng.uniform(0.12, 0.22)
        bar_half = rng.uniform(0.03, 0.07)
        # the bar moves against the disk, so they cross mid-episode
        bar_from, bar_to = (0.95, 0.25) if x1 > x0 else (0.05, 0.75)
    frames, masks, centers = [], [], []
    for t in range(n_frames):
        s = t / max(n_frames - 1, 1)
        cx = w * (x0 + (x1 - x0) * s)
        cy = h * (y0 + wobble * np.sin(2 * np.pi * s))
        img = bg.copy()
        if distractor:
            # A square moving across the upper band; it is not task-relevant.
            sx, sy, half = w * (sq_x0 + (sq_x1 - sq_x0) * s), h * sq_y, 0.09 * min(h, w)
            a0, a1 = int(round(sx - half)), int(round(sx + half))
            b0, b1 = int(round(sy - half)), int(round(sy + half))
            img[max(b0, 0):max(b1, 0), max(a0, 0):max(a1, 0)] = sq_color
        a = _disk_alpha(h, w, cx, cy, r)
        img = img * (1 - a[..., None]) + color * a[..., None]
        vis = a.copy()
        if occluder:
            # A vertical grey bar sweeping across, in front of the disk mid-episode.
            bx, half_w = w * (bar_from + (bar_to - bar_from) * s), bar_half * w
            c0, c1 = max(int(round(bx - half_w)), 0), max(int(round(bx + half_w)), 0)
            img[:, c0:c1] = (90.0, 90.0, 95.0)
            vis[:, c0:c1] = 0.0
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        masks.append(vis.astype(np.float32))
        centers.append((cx, cy))
    return SyntheticEpisode(np.stack(frames), np.stack(masks), np.asarray(centers, np.float32))


def write_frames(episode: SyntheticEpisode, folder: str | Path) -> list[Path]:
    """Write frames as ``00000.png`` ... into ``folder`` (created); returns the paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, f in enumerate(episode.frames):
        p = folder / f"{i:05d}.png"
        Image.fromarray(f).save(p)
        paths.append(p)
    return paths


def prompt_points(mask: np.ndarray, *, n_pos: int = 1, n_neg: int = 3, seed: int = 0,
                  min_piece: float = 0.05) -> list[tuple[float, float, int]]:
    """Points a script places from a ground-truth mask: positives deep inside, negatives far outside.

    Positive points are the pixels farthest from the mask edge (what an annotator clicks: the middle),
    ``n_pos`` of them in each visible piece of the object that holds at least ``min_piece`` of its area
    (an occluder can cut an object in two; an annotator clicks both halves). Negatives are random pixels
    well away from the object. Returns ``(x, y, label)``, label 1 positive and 0 negative, in pixels.
    """
    from scipy import ndimage

    fg = mask > 0.5
    if not fg.any():
        raise ValueError("the ground-truth mask is empty: nothing to place positive points on")
    rng = np.random.default_rng(seed)
    pieces, n = ndimage.label(fg)
    areas = np.bincount(pieces.ravel())[1:]
    pts: list[tuple[float, float, int]] = []
    for k in np.argsort(-areas):
        if areas[k] < min_piece * areas.sum():
            continue
        piece = pieces == k + 1
        inside = ndimage.distance_transform_edt(piece)
        work = inside.copy()
        for _ in range(n_pos):
            y, x = np.unravel_index(int(np.argmax(work)), work.shape)
            if work[y, x] <= 0:
                break
            pts.append((float(x) + 0.5, float(y) + 0.5, 1))
            yy, xx = np.ogrid[: work.shape[0], : work.shape[1]]
            work[(yy - y) ** 2 + (xx - x) ** 2 < (0.5 * inside[y, x] + 1) ** 2] = 0
    outside = ndimage.distance_transform_edt(~fg)
    far = np.argwhere(outside > max(4.0, 0.08 * min(mask.shape)))
    if len(far) and n_neg:
        for y, x in far[rng.choice(len(far), size=min(n_neg, len(far)), replace=False)]:
            pts.append((float(x) + 0.5, float(y) + 0.5, 0))
    return pts


def corrective_clicks(segment, image: np.ndarray, mask: np.ndarray, points: list[tuple[float, float, int]],
                      n_clicks: int = 2, min_error: float = 0.02) -> tuple[list[tuple[float, float, int]], np.ndarray]:
    """Simulate an annotator fixing a key frame: click the middle of the largest wrong region, repeat.

    The usual protocol of interactive-segmentation benchmarks: a negative click on the largest region
    wrongly included, or a positive one on the largest region missed, at its pixel farthest from the
    region's edge; stop after ``n_clicks`` or when the largest error is below ``min_error`` of the object
    area. ``segment(image, points) -> alpha``. Returns the points and the last alpha.
    """
    from scipy import ndimage

    pts = list(points)
    alpha = segment(image, pts)
    fg = mask > 0.5
    for _ in range(n_clicks):
        pred = alpha > 0.5
        best = None
        for wrong, label in ((pred & ~fg, 0), (~pred & fg, 1)):
            regions, n = ndimage.label(wrong)
            if not n:
                continue
            areas = np.bincount(regions.ravel())[1:]
            k = int(np.argmax(areas))
            if best is None or areas[k] > best[0]:
                best = (int(areas[k]), regions == k + 1, label)
        if best is None or best[0] < min_error * max(int(fg.sum()), 1):
            break
        depth = ndimage.distance_transform_edt(best[1])
        y, x = np.unravel_index(int(np.argmax(depth)), depth.shape)
        pts.append((float(x) + 0.5, float(y) + 0.5, best[2]))
        alpha = segment(image, pts)
    return pts, alpha
