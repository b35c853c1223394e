"""A small built-in two-camera LeRobot v3 dataset with relevance masks, for demos and tests.

The scene is a 2-D reaching task: a point robot (blue disc) must move to a target (red square) whose
position varies per episode; a distractor (a green blob of random shape) is present in some episodes and
is irrelevant. The ``top`` camera sees the whole table; the ``wrist`` camera sees a window that follows
the robot. The action is the velocity towards the target, so a policy must look at the target to act
well — the situation AFP is built for. Relevance masks mark the target and the robot with soft edges.

Nothing is downloaded: everything is drawn with numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from afp.constants import MASK_STORE_DIRNAME, image_feature_key, mask_feature_key
from afp.errors import OutputExistsError, UserError
from afp.extras import require_package
from afp.mask_store import MaskStore

CAMERAS = ("top", "wrist")


class ToyDataError(UserError, ValueError):
    """A toy dataset request that cannot be built (the message names the bad field)."""


@dataclass(frozen=True)
class ToySpec:
    episodes: int = 8
    frames: int = 20
    size: int = 64
    distractor_prob: float = 0.5
    fps: int = 10
    seed: int = 0
    masks: str = "both"  # "feature", "store" or "both"


def _soft_disc(h: int, w: int, cy: float, cx: float, r: float, edge: float = 1.5) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.sqrt((yy - cy) ** 2 + (xx - cx) ** 2)
    return np.clip((r + edge - d) / (2 * edge), 0, 1)


def _soft_box(h: int, w: int, cy: float, cx: float, half: float, edge: float = 1.5) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.maximum(np.abs(yy - cy), np.abs(xx - cx))
    return np.clip((half + edge - d) / (2 * edge), 0, 1)


def _render(size: int, agent: np.ndarray, target: np.ndarray, distractor: np.ndarray | None, rng_tex: np.ndarray,
            view: str) -> tuple[np.ndarray, np.ndarray]:
    """Draw one camera: returns (uint8 RGB [H,W,3], relevance mask float32 [H,W])."""
    h = w = size
    if view == "top":
        scale, origin = size, np.zeros(2)
    else:  # wrist: a 2x zoomed window centred on the agent
        scale, origin = 2 * size, agent - 0.25
    def to_px(p: np.ndarray) -> tuple[float, float]:
        q = (p - origin) * scale
        return float(q[1]), float(q[0])  # (row, col) from (y, x)
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.array([0.82, 0.78, 0.70])  # table
    img += rng_tex[:h, :w, None] * 0.06
    zoom = scale / size
    a = _soft_disc(h, w, *to_px(agent), r=0.06 * size * zoom)
    t = _soft_box(h, w, *to_px(target), half=0.05 * size * zoom)
    d = np.zeros((h, w), np.float32)
    if distractor is not None:
        cy, cx = to_px(distractor[:2])
        d = np.maximum(_soft_disc(h, w, cy, cx, r=0.07 * size * zoom), _soft_box(h, w, cy + 0.05 * size * zoom, cx, half=0.04 * size * zoom))
    for m, col in ((d, (0.2, 0.65, 0.25)), (t, (0.85, 0.15, 0.15)), (a, (0.15, 0.3, 0.85))):
        img = img * (1 - m[..., None]) + np.array(col, np.float32) * m[..., None]
    mask = np.maximum(a, t).astype(np.float32)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8), mask


def features(size: int, with_mask_features: bool) -> dict:
    feats: dict = {}
    for cam in CAMERAS:
        feats[image_feature_key(cam)] = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    feats["observation.state"] = {"dtype": "float32", "shape": (2,), "names": ["x", "y"]}
    feats["action"] = {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}
    if with_mask_features:
        for cam in CAMERAS:
            feats[mask_feature_key(cam)] = {"dtype": "float32", "shape": (1, size, size), "names": ["channel", "height", "width"]}
    return feats


def expert_action(agent: np.ndarray, target: np.ndarray, max_step: float = 0.06) -> np.ndarray:
    """Move straight at the target, at most ``max_step`` per frame (normalised to [-1, 1])."""
    delta = target - agent
    n = float(np.linalg.norm(delta))
    step = delta if n <= max_step else delta / n * max_step
    return (step / max_step).astype(np.float32)


def build_toy_dataset(root: str | Path, spec: ToySpec = ToySpec(), repo_id: str = "afp/toy-reach") -> Path:
    """Write the toy dataset to ``root`` (must not exist) and return it. Masks per ``spec.masks``."""
    require_package("lerobot", "lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise OutputExistsError(f"{root} already exists; choose a new folder for the toy dataset")
    if spec.masks not in ("feature", "store", "both"):
        raise ToyDataError(f"masks must be 'feature', 'store' or 'both', got {spec.masks!r}")
    rng = np.random.default_rng(spec.seed)
    with_feats = spec.masks in ("feature", "both")
    ds = LeRobotDataset.create(repo_id, fps=spec.fps, features=features(spec.size, with_feats), root=root,
                               use_videos=False, image_writer_threads=0, video_backend="pyav")
    store = MaskStore(root / MASK_STORE_DIRNAME, create=True) if spec.masks in ("store", "both") else None
    for ep in range(spec.episodes):
        agent = rng.uniform(0.15, 0.85, 2)
        target = rng.uniform(0.15, 0.85, 2)
        while np.linalg.norm(target - agent) < 0.3:
            target = rng.uniform(0.15, 0.85, 2)
        distractor = rng.uniform(0.1, 0.9, 2) if rng.random() < spec.distractor_prob else None
        tex = rng.random((spec.size, spec.size)).astype(np.float32)
        ep_masks: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
        for _ in range(spec.frames):
            act = expert_action(agent, target)
            frame: dict = {"task": "move the blue robot to the red square",
                           "observation.state": agent.astype(np.float32), "action": act}
            for cam in CAMERAS:
                img, m = _render(spec.size, agent, target, distractor, tex, cam)
                frame[image_feature_key(cam)] = img
                if with_feats:
                    frame[mask_feature_key(cam)] = m[None]
                ep_masks[cam].append(m)
            ds.add_frame(frame)
            agent = np.clip(agent + act * 0.06 + rng.normal(0, 0.005, 2), 0.0, 1.0)
        ds.save_episode()
        if store is not None:
            store.write_episode(ep, {c: torch.from_numpy(np.stack(v)) for c, v in ep_masks.items()})
    ds.finalize()
    if store is not None:
        store.set_meta(source="afp.toydata", seed=spec.seed)
    return root


def toy_summary(spec: ToySpec) -> str:
    """One line describing the toy dataset for logs."""
    return (f"toy reach: {spec.episodes} episodes x {spec.frames} frames, 2 cameras {spec.size}px, "
            f"distractor p={spec.distractor_prob}, seed {spec.seed}, masks={spec.masks}, "
            f"{spec.episodes * spec.frames} frames")
