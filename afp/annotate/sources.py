"""Where frames come from: a folder of images, a video file, or one episode+camera of a LeRobot dataset.

Every source is opened eagerly and checked whole (every frame readable, one resolution), because a
problem found at frame 300 after the annotator has worked on frame 0 costs them their work; the
message says which file and what was expected. Frames are RGB ``uint8`` ``[H, W, 3]``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from PIL import Image, UnidentifiedImageError

from afp.constants import image_feature_key
from afp.errors import UserError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
MAX_FRAMES = 5000  # decoded sources are held in memory; longer episodes should be split


class SourceError(UserError, ValueError):
    """A source cannot be annotated as it is; the message tells the user what to fix."""


class FrameSource(Protocol):
    """What the session needs from a source."""

    name: str
    root: Path

    @property
    def n_frames(self) -> int: ...

    @property
    def size(self) -> tuple[int, int]: ...  # (H, W)

    def frame(self, index: int) -> np.ndarray: ...

    def describe(self) -> dict: ...


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _to_rgb(img: Image.Image) -> np.ndarray:
    if img.mode in ("I;16", "I", "F"):
        arr = np.asarray(img, np.float32)
        arr = (arr - arr.min()) / max(float(np.ptp(arr)), 1e-9) * 255.0
        img = Image.fromarray(arr.astype(np.uint8))
    return np.asarray(img.convert("RGB"), np.uint8)


def _check_index(index: int, n: int) -> int:
    if not 0 <= int(index) < n:
        raise IndexError(f"frame {index} out of range (0..{n - 1})")
    return int(index)


@dataclass
class FolderSource:
    """Image files in one folder, in natural order (``2.png`` before ``10.png``)."""

    root: Path
    name: str = ""
    files: list[Path] = field(default_factory=list)
    _size: tuple[int, int] = (0, 0)

    @classmethod
    def open(cls, folder: str | Path) -> "FolderSource":
        folder = Path(folder).resolve()
        if not folder.is_dir():
            raise SourceError(f"{folder} is not a folder")
        files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                       key=lambda p: _natural_key(p.name))
        if not files:
            raise SourceError(
                f"{folder} holds no image frames (expected files ending in {', '.join(IMAGE_SUFFIXES)})")
        if len(files) > MAX_FRAMES:
            raise SourceError(f"{folder} has {len(files)} frames; at most {MAX_FRAMES} per episode are supported")
        sizes: dict[tuple[int, int], list[str]] = {}
        bad: list[str] = []
        for p in files:
            try:
                with Image.open(p) as im:
                    im.verify()
                with Image.open(p) as im:
                    w, h = im.size
            except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
                bad.append(f"{p.name} ({e.__class__.__name__}: {e})")
                continue
            sizes.setdefault((h, w), []).append(p.name)
        if bad:
            shown = "; ".join(bad[:5]) + (f"; and {len(bad) - 5} more" if len(bad) > 5 else "")
            raise SourceError(f"{len(bad)} unreadable frame(s) in {folder}: {shown}")
        if len(sizes) > 1:
            parts = ", ".join(f"{w}x{h} ({len(n)} frames, e.g. {n[0]})" for (h, w), n in sizes.items())
            raise SourceError(f"frames in {folder} have mixed resolutions: {parts}; "
                              "all frames of an episode must be one size")
        return cls(root=folder, name=folder.name, files=files, _size=next(iter(sizes)))

    @property
    def n_frames(self) -> int:
        return len(self.files)

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def frame(self, index: int) -> np.ndarray:
        p = self.files[_check_index(index, self.n_frames)]
        with Image.open(p) as im:
            arr = _to_rgb(im)
        if arr.shape[:2] != self._size:
            raise SourceError(f"{p.name} changed size on disk: now {arr.shape[1]}x{arr.shape[0]}")
        return arr

    def describe(self) -> dict:
        return {"kind": "folder", "path": str(self.root), "files": [p.name for p in self.files]}


@dataclass
class ArraySource:
    """Frames already decoded into memory (videos, LeRobot episodes, tests)."""

    root: Path
    name: str
    frames: np.ndarray  # [T, H, W, 3] uint8
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.dtype != np.uint8:
            raise SourceError(f"expected frames [T, H, W, 3] uint8, got {self.frames.shape} {self.frames.dtype}")
        if len(self.frames) == 0:
            raise SourceError(f"{self.name}: the source has no frames")

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def frame(self, index: int) -> np.ndarray:
        return self.frames[_check_index(index, self.n_frames)]

    def describe(self) -> dict:
        return dict(self.info)


def open_video(path: str | Path) -> ArraySource:
    """Decode a video file with OpenCV (frames kept in memory)."""
    import cv2

    path = Path(path).resolve()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SourceError(f"{path} could not be opened as a video (is it a valid {'/'.join(VIDEO_SUFFIXES)} file?)")
    frames = []
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            if frames and bgr.shape != frames[0].shape:
                raise SourceError(f"{path}: frame {len(frames)} is {bgr.shape[1]}x{bgr.shape[0]}, "
                                  f"earlier frames {frames[0].shape[1]}x{frames[0].shape[0]}")
            frames.append(bgr[..., ::-1])
            if len(frames) > MAX_FRAMES:
                raise SourceError(f"{path} has more than {MAX_FRAMES} frames; split it into episodes")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    if not frames:
        raise SourceError(f"{path} contains no decodable video frames")
    return ArraySource(root=path.parent, name=path.stem, frames=np.ascontiguousarray(np.stack(frames)),
                       info={"kind": "video", "path": str(path), "fps": fps})


# -- LeRobot datasets -------------------------------------------------------------------------------

def is_lerobot_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


@dataclass(frozen=True)
class LeRobotInfo:
    """What the page needs to offer a choice: episodes and cameras, read from ``meta/info.json``."""

    root: Path
    cameras: list[str]  # full keys: observation.images.<cam>
    n_episodes: int
    fps: float

    @classmethod
    def read(cls, root: str | Path) -> "LeRobotInfo":
        root = Path(root).resolve()
        try:
            info = json.loads((root / "meta" / "info.json").read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SourceError(f"{root} looks like a LeRobot dataset but meta/info.json is unreadable: {e}") from e
        feats = info.get("features", {})
        cams = sorted(k for k, v in feats.items() if isinstance(v, dict) and v.get("dtype") in ("image", "video"))
        if not cams:
            raise SourceError(f"LeRobot dataset {root} has no image or video features to annotate")
        return cls(root=root, cameras=cams, n_episodes=int(info.get("total_episodes", 0)),
                   fps=float(info.get("fps", 0)))


def open_lerobot(root: str | Path, episode: int, camera: str) -> ArraySource:
    """Decode one camera of one episode (pyav backend: no torchcodec/FFmpeg shared libraries needed)."""
    from afp.extras import require_package

    require_package("lerobot", "lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = LeRobotInfo.read(root)
    key = image_feature_key(camera)
    if key not in info.cameras:
        raise SourceError(f"camera {camera!r} not in dataset {info.root} (has {', '.join(info.cameras)})")
    if not 0 <= int(episode) < max(info.n_episodes, 1):
        raise SourceError(f"episode {episode} not in dataset {info.root} (0..{info.n_episodes - 1})")
    try:
        ds = LeRobotDataset(info.root.name, root=info.root, episodes=[int(episode)], video_backend="pyav")
    except Exception as e:  # lerobot raises many kinds for a broken dataset; the user needs the message
        raise SourceError(f"could not open LeRobot dataset {info.root}: {e.__class__.__name__}: {e}") from e
    frames = []
    for i in range(len(ds)):
        t = ds[i][key]
        arr = t.detach().cpu().numpy()
        if arr.ndim == 3 and arr.shape[0] in (1, 3):
            arr = np.moveaxis(arr, 0, -1)
        if arr.dtype != np.uint8:
            arr = np.clip(arr * 255.0 + 0.5, 0, 255).astype(np.uint8)
        if arr.shape[-1] == 1:
            arr = np.repeat(arr, 3, axis=-1)
        frames.append(arr)
    if not frames:
        raise SourceError(f"episode {episode} of {info.root} has no frames")
    short = key.rsplit(".", 1)[-1]
    return ArraySource(root=info.root, name=f"episode_{int(episode):06d}", frames=np.stack(frames),
                       info={"kind": "lerobot", "path": str(info.root), "episode": int(episode), "camera": short,
                             "camera_key": key, "fps": info.fps})


def open_source(path: str | Path, *, episode: int | None = None, camera: str | None = None) -> FrameSource:
    """Open whatever ``path`` is. A LeRobot dataset needs ``episode`` and ``camera`` (the page asks)."""
    p = Path(path).expanduser()
    if not p.exists():
        raise SourceError(f"{p} does not exist (expected a folder of frames, a video file or a LeRobot dataset)")
    p = p.resolve()
    if p.is_dir():
        if is_lerobot_dataset(p):
            info = LeRobotInfo.read(p)
            return open_lerobot(p, 0 if episode is None else episode, camera or info.cameras[0])
        return FolderSource.open(p)
    if p.suffix.lower() in VIDEO_SUFFIXES:
        return open_video(p)
    raise SourceError(f"{p} is neither a folder of frames, a LeRobot dataset nor a video ({', '.join(VIDEO_SUFFIXES)})")
