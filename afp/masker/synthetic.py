"""Small synthetic mask datasets in every format the masker reads, for tests, demos and smoke runs.

Each episode shows a textured background with a few moving shapes; the *relevant* shape (named in the
instruction, e.g. "pick up the red disc") has mask 1 with a soft edge, the distractors have mask 0.
So the masker can only score well by using the instruction or the target's appearance.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

COLORS = {"red": (220, 40, 40), "green": (40, 190, 60), "blue": (50, 80, 230), "yellow": (230, 210, 40)}


def synthetic_episode(n_frames: int, height: int, width: int, seed: int, target: str = "red",
                      n_distractors: int = 1) -> tuple[np.ndarray, np.ndarray, str]:
    """``(frames [n, H, W, 3] uint8, masks [n, H, W] float32 in [0, 1], instruction)``."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    base = rng.uniform(60, 140, size=3)
    tex = (np.sin(xx / rng.uniform(3, 8)) * np.cos(yy / rng.uniform(3, 8)))[..., None] * 20
    background = np.clip(base + tex + rng.normal(0, 6, size=(height, width, 3)), 0, 255)
    names = [target] + [c for c in COLORS if c != target][:n_distractors]
    r = 0.16 * min(height, width)
    objs = []
    for _ in names:
        start = rng.uniform([r, r], [width - r, height - r])
        vel = rng.uniform(-1, 1, size=2) * min(height, width) / max(n_frames, 1) * 0.6
        objs.append((start, vel))
    frames = np.zeros((n_frames, height, width, 3), np.uint8)
    masks = np.zeros((n_frames, height, width), np.float32)
    for t in range(n_frames):
        img = background.copy()
        for k, (name, (p0, v)) in enumerate(zip(names, objs)):
            cx = np.clip(p0[0] + v[0] * t, r, width - r)
            cy = np.clip(p0[1] + v[1] * t, r, height - r)
            d = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
            soft = np.clip(r - d + 0.5, 0, 1)  # anti-aliased disc: a continuous edge
            img = img * (1 - soft[..., None]) + np.array(COLORS[name]) * soft[..., None]
            if k == 0:
                masks[t] = np.maximum(masks[t], soft)
        frames[t] = np.clip(img, 0, 255).astype(np.uint8)
    return frames, masks, f"pick up the {target} disc"


def write_paper_layout(root: str | Path, *, scenarios: int = 2, episodes: int = 2, n_frames: int = 6,
                       size: tuple[int, int] = (48, 64), seed: int = 0, foreground: bool = False,
                       task_file: bool = True) -> Path:
    """``root/<scenario>/<episode>/{image,alpha[,foreground]}/`` PNGs plus ``task_description.txt``."""
    from PIL import Image

    root = Path(root)
    targets = list(COLORS)
    for s in range(scenarios):
        for e in range(episodes):
            frames, masks, text = synthetic_episode(n_frames, *size, seed=seed * 1000 + s * 100 + e,
                                                    target=targets[s % len(targets)])
            ep = root / f"scene_{s}" / f"ep_{e:03d}"
            for sub in ("image", "alpha") + (("foreground",) if foreground else ()):
                (ep / sub).mkdir(parents=True, exist_ok=True)
            for t in range(n_frames):
                Image.fromarray(frames[t]).save(ep / "image" / f"{t:05d}.png")
                Image.fromarray((masks[t] * 255).round().astype(np.uint8)).save(ep / "alpha" / f"{t:05d}.png")
                if foreground:
                    Image.fromarray(frames[t]).save(ep / "foreground" / f"{t:05d}.png")
            if task_file:
                (ep / "task_description.txt").write_text(text + "\n")
    return root


def write_lerobot(root: str | Path, *, episodes: int = 2, n_frames: int = 6, size: tuple[int, int] = (48, 64),
                  cameras: tuple[str, ...] = ("top",), seed: int = 0, masks: str = "feature", fps: int = 10,
                  video: bool = False) -> Path:
    """A LeRobot v3 dataset with masks as features or in a store; frames as PNG images, or as video
    (``video=True``: encoded by LeRobot's default codec, decoded with pyav when read).

    ``masks="feature"`` adds ``observation.afp_mask.<cam>`` float32 ``(1, H, W)``; ``"store"`` writes
    them to ``<root>/afp_masks`` (a :class:`~afp.mask_store.MaskStore`); ``"none"`` writes no masks.
    """
    import torch

    from afp.constants import MASK_STORE_DIRNAME, image_feature_key, mask_feature_key
    from afp.mask_store import MaskStore
    from afp.masker.sources import _quiet_lerobot

    _quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if masks not in ("feature", "store", "none"):
        raise ValueError(f"masks must be 'feature', 'store' or 'none', got {masks!r}")
    h, w = size
    feats = {image_feature_key(c): {"dtype": "video" if video else "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
             for c in cameras}
    if masks == "feature":
        feats.update({mask_feature_key(c): {"dtype": "float32", "shape": (1, h, w), "names": None} for c in cameras})
    feats["observation.state"] = {"dtype": "float32", "shape": (2,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (2,), "names": None}
    root = Path(root)
    ds = LeRobotDataset.create(f"local/{root.name}", fps=fps, features=feats, root=root, use_videos=video)
    targets = list(COLORS)
    store_masks: dict[int, dict[str, np.ndarray]] = {}
    for e in range(episodes):
        per_cam = {c: synthetic_episode(n_frames, h, w, seed=seed * 1000 + e * 10 + k, target=targets[e % len(targets)])
                   for k, c in enumerate(cameras)}
        text = next(iter(per_cam.values()))[2]
        for t in range(n_frames):
            frame = {"observation.state": np.zeros(2, np.float32), "action": np.full(2, math.sin(t), np.float32),
                     "task": text}
            for c, (fr, mk, _) in per_cam.items():
                frame[image_feature_key(c)] = fr[t]
                if masks == "feature":
                    frame[mask_feature_key(c)] = mk[t][None]
            ds.add_frame(frame)
        ds.save_episode()
        store_masks[e] = {c: mk for c, (_, mk, _) in per_cam.items()}
    ds.finalize()
    if masks == "store":
        store = MaskStore(root / MASK_STORE_DIRNAME, create=True)
        for e, cams in store_masks.items():
            store.write_episode(e, {c: torch.from_numpy(m) for c, m in cams.items()})
    return root
