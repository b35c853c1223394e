"""Distractor-paste augmentation (beyond the paper): a copy of the fine-tuning set with random textured
patches pasted into some frames and the relevance mask set to zero under them.

The patches are synthetic (a random colour with stripes, checks or noise, as a rectangle or an ellipse),
never crops of the scene: a pasted copy of the cube with a zero mask would teach the policy to ignore
cubes. A frame gets patches with probability ``prob``; each camera of it 1-3 patches of 10-30% of the
image side. The copy is made once, seeded, and trained on like any dataset (the augmentation is fixed
per frame, not redrawn every epoch: the honest cost of keeping the trainer untouched).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from afp.constants import MASK_STORE_DIRNAME, camera_short_name


def texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A float [h, w, 3] patch in [0, 1]: one colour modulated by stripes, checks or noise."""
    base = rng.uniform(0.05, 1.0, size=3)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    kind = int(rng.integers(3))
    period = float(rng.uniform(3, 8))
    if kind == 0:
        mod = 0.5 + 0.5 * np.sin(2 * np.pi * (xx * np.cos(rng.uniform(0, np.pi)) + yy) / period)
    elif kind == 1:
        mod = ((xx // period + yy // period) % 2).astype(np.float32)
    else:
        mod = rng.uniform(0, 1, size=(h, w)).astype(np.float32)
    other = rng.uniform(0.05, 1.0, size=3)
    return np.clip(base * mod[..., None] + other * (1 - mod[..., None]), 0, 1).astype(np.float32)


def paste_patches(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, *, count: tuple[int, int] = (1, 3),
                  size_frac: tuple[float, float] = (0.10, 0.30)) -> tuple[np.ndarray, np.ndarray]:
    """Paste patches into ``image`` (float [H, W, 3]) and zero ``mask`` ([H, W]) under them; returns copies."""
    img, m = image.copy(), mask.copy()
    H, W = m.shape
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        h = max(2, int(H * rng.uniform(*size_frac)))
        w = max(2, int(W * rng.uniform(*size_frac)))
        top, left = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        alpha = np.ones((h, w), np.float32)
        if rng.uniform() < 0.5:  # an ellipse inside the box
            yy, xx = np.mgrid[0:h, 0:w]
            alpha = ((((yy + 0.5) / h - 0.5) ** 2 + ((xx + 0.5) / w - 0.5) ** 2) <= 0.25).astype(np.float32)
        tex = texture(h, w, rng)
        region = img[top : top + h, left : left + w]
        img[top : top + h, left : left + w] = region * (1 - alpha[..., None]) + tex * alpha[..., None]
        m[top : top + h, left : left + w] *= 1 - alpha
    return img, m


def paste_dataset(src: Path, out: Path, *, prob: float, seed: int) -> dict[str, Any]:
    """Write the augmented copy of the LeRobot dataset ``src`` (with its mask store) into ``out``."""
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from afp.mask_store import MaskStore
    from afp.masker.sources import episode_bounds, open_lerobot

    ds = open_lerobot(src)
    feats = {k: v for k, v in ds.meta.features.items() if k.startswith("observation.") or k == "action"}
    cams = [k for k, v in feats.items() if v["dtype"] in ("image", "video")]
    gt = MaskStore(src / MASK_STORE_DIRNAME)
    if out.exists():
        shutil.rmtree(out)
    new = LeRobotDataset.create(repo_id=f"afp-study/{out.name}", fps=ds.meta.fps, features=feats, root=out,
                                robot_type=ds.meta.robot_type, use_videos=False, video_backend="pyav")
    rng = np.random.default_rng(seed)
    pasted = frames = 0
    new_masks: list[dict[str, torch.Tensor]] = []
    short = {c: camera_short_name(c) for c in cams}
    try:
        for ep, start, stop, _task in episode_bounds(ds):
            masks = gt.read_episode(ep)
            ep_masks = {short[c]: masks[short[c]].clone() for c in cams}
            for i in range(start, stop):
                item = ds[i]
                t = int(item["frame_index"])
                frame: dict[str, Any] = {k: item[k].numpy() for k in feats if k not in cams}
                hit = rng.uniform() < prob
                pasted += int(hit)
                frames += 1
                for c in cams:
                    img = item[c].permute(1, 2, 0).float().clamp(0, 1).numpy()
                    if hit:
                        img, m = paste_patches(img, ep_masks[short[c]][t].numpy(), rng)
                        ep_masks[short[c]][t] = torch.from_numpy(m)
                    frame[c] = (img * 255).round().astype(np.uint8)
                frame["task"] = item["task"]
                new.add_frame(frame)
            new.save_episode()
            new_masks.append(ep_masks)
    finally:
        new.finalize()
    store = MaskStore(out / MASK_STORE_DIRNAME, create=True)
    for ep, m in enumerate(new_masks):
        store.write_episode(ep, m)
    store.set_meta(source=f"{src} + distractor paste", prob=prob, seed=seed, episode_seeds=gt.meta.get("episode_seeds"))
    return {"dataset": str(out), "frames": frames, "pasted_frames": pasted, "prob": prob, "seed": seed}

