"""Readers that turn mask-annotated data into a flat list of episodes (one camera each).

Three sources share one shape, :class:`Episode`:

(a) the paper's released layout ``root/<scenario>/<episode>/{image,alpha[,foreground]}/`` with an
    optional ``task_description.txt`` in the episode (or scenario) folder;
(b) LeRobot v3 datasets whose masks are features ``observation.afp_mask.<cam>`` or live in a
    :class:`~afp.mask_store.MaskStore` (default ``<root>/afp_masks``);
(c) ``afp sim collect`` exports, which are (b).

Frames are loaded lazily (datasets can be large); an episode knows its length and how to load frame i.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from afp.constants import MASK_STORE_DIRNAME, camera_short_name, mask_feature_key
from afp.errors import UserError
from afp.mask_store import MaskStore

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
TASK_FILE = "task_description.txt"


class DataSourceError(UserError, ValueError):
    """A dataset folder does not look like any supported source, or is inconsistent."""


@dataclass
class Episode:
    """One camera's frames of one episode with their masks."""

    source: str
    scenario: str
    name: str
    n_frames: int
    instruction: str | None
    load: Callable[[int], tuple[torch.Tensor, torch.Tensor]] = field(repr=False)
    """``i -> (image [3, H, W] float in [0, 1], mask [H, W] float in [0, 1])``."""
    load_foreground: Callable[[int], torch.Tensor] | None = field(default=None, repr=False)
    episode_index: int | None = None
    camera: str | None = None


def _read_rgb(path: Path) -> torch.Tensor:
    from PIL import Image

    with Image.open(path) as im:
        arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float() / 255.0


def _read_gray(path: Path) -> torch.Tensor:
    from PIL import Image

    with Image.open(path) as im:
        if im.mode in ("I;16", "I;16B", "I"):
            arr = np.asarray(im, dtype=np.float32) / 65535.0
        else:
            arr = np.asarray(im.convert("L"), dtype=np.float32) / 255.0
    return torch.from_numpy(arr.copy())


def _resize_like(mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(mask.shape[-2:]) == tuple(size):
        return mask
    return torch.nn.functional.interpolate(mask[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]


def _frames(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _read_task(*folders: Path) -> str | None:
    for f in folders:
        p = f / TASK_FILE
        if p.is_file():
            text = p.read_text(encoding="utf-8").strip()
            if text:
                return text.splitlines()[0].strip()
    return None


def read_paper_layout(root: str | Path) -> list[Episode]:
    """Episodes of ``root/<scenario>/<episode>/{image,alpha[,foreground]}/`` (frames matched by sorted name)."""
    root = Path(root)
    if not root.exists():
        raise DataSourceError(f"dataset {root} does not exist; pass --dataset a paper-layout folder or a LeRobot v3 dataset")
    if not root.is_dir():
        raise DataSourceError(f"{root} is not a folder; pass --dataset a paper-layout folder or a LeRobot v3 dataset")
    episodes: list[Episode] = []
    for scen in sorted(p for p in root.iterdir() if p.is_dir()):
        for ep in sorted(p for p in scen.iterdir() if p.is_dir()):
            img_dir, alpha_dir, fg_dir = ep / "image", ep / "alpha", ep / "foreground"
            if not img_dir.is_dir():
                continue
            if not alpha_dir.is_dir():
                raise DataSourceError(f"{ep} has image/ but no alpha/ (the mask folder)")
            images, alphas = _frames(img_dir), _frames(alpha_dir)
            if len(images) != len(alphas):
                raise DataSourceError(f"{ep}: {len(images)} images but {len(alphas)} alpha masks")
            if not images:
                continue
            fgs = _frames(fg_dir) if fg_dir.is_dir() else []
            if fgs and len(fgs) != len(images):
                raise DataSourceError(f"{ep}: {len(images)} images but {len(fgs)} foreground frames")

            def load(i: int, images: list[Path] = images, alphas: list[Path] = alphas) -> tuple[torch.Tensor, torch.Tensor]:
                img = _read_rgb(images[i])
                return img, _resize_like(_read_gray(alphas[i]), tuple(img.shape[-2:])).clamp(0, 1)

            def load_fg(i: int, fgs: list[Path] = fgs) -> torch.Tensor:
                return _read_rgb(fgs[i])

            episodes.append(Episode("paper", scen.name, f"{scen.name}/{ep.name}", len(images), _read_task(ep, scen),
                                    load, load_fg if fgs else None))
    if not episodes:
        raise DataSourceError(f"{root} holds no episodes of the form <scenario>/<episode>/image + alpha/")
    return episodes


def _quiet_lerobot() -> None:
    """LeRobot 0.6.1 logs a long torchcodec traceback when FFmpeg's shared libraries are missing, then
    falls back to pyav, which we ask for explicitly anyway."""
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    try:
        import datasets

        datasets.disable_progress_bars()
    except ImportError:  # pragma: no cover - lerobot brings datasets
        pass


def _brief(e: BaseException) -> str:
    """An exception as one short line, for messages that quote a library's error."""
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text[:300]}"


def read_frame(dataset, idx: int):
    """``dataset[idx]``, with a failure to read or decode it (a truncated parquet or video file) as a
    :class:`DataSourceError` naming the frame and the fix."""
    try:
        return dataset[idx]
    except (DataSourceError, KeyboardInterrupt):
        raise
    except Exception as e:  # noqa: BLE001 - pyarrow, pyav and LeRobot raise many types for damaged files
        root = getattr(dataset, "root", "the dataset")
        raise DataSourceError(f"could not read frame {idx} of {root} ({_brief(e)}); a parquet or video file of "
                              "the dataset may be truncated or corrupt: re-download or re-create it") from e


def is_lerobot_dataset(root: str | Path) -> bool:
    return (Path(root) / "meta" / "info.json").is_file()


def open_lerobot(root: str | Path, repo_id: str | None = None):
    """``LeRobotDataset`` for a local folder, decoding video with pyav (never torchcodec, never the hub)."""
    from afp.extras import require_package

    require_package("lerobot", "lerobot")
    _quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not root.exists():
        raise DataSourceError(f"dataset {root} does not exist; pass --dataset the folder of a LeRobot v3 dataset")
    if not is_lerobot_dataset(root):
        raise DataSourceError(f"{root} is not a LeRobot v3 dataset (no meta/info.json); pass --dataset the folder "
                              "of a LeRobot v3 dataset")
    try:
        return LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend="pyav")
    except Exception as e:  # noqa: BLE001 - LeRobot/pyarrow raise many types for a damaged dataset
        raise DataSourceError(f"could not open the LeRobot dataset {root} ({_brief(e)}); "
                              "a metadata or parquet file may be truncated or corrupt: re-download or re-create it") from e


class LeRobotFrames:
    """Frame access by global index with a small LRU cache (a clip reads each frame once per camera)."""

    def __init__(self, dataset, size: int = 64) -> None:
        self.dataset = dataset
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self._size = size

    def __getitem__(self, idx: int) -> dict:
        if idx in self._cache:
            self._cache.move_to_end(idx)
            return self._cache[idx]
        item = read_frame(self.dataset, idx)
        self._cache[idx] = item
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return item


def episode_bounds(dataset) -> list[tuple[int, int, int, str | None]]:
    """``(episode_index, from, to, task)`` for every episode of a LeRobot dataset."""
    out = []
    for row in dataset.meta.episodes:
        tasks = row.get("tasks") or []
        out.append((int(row["episode_index"]), int(row["dataset_from_index"]), int(row["dataset_to_index"]),
                    str(tasks[0]) if len(tasks) else None))
    return out


def read_lerobot(root: str | Path, *, repo_id: str | None = None, mask_store: str | Path | None = None,
                 cameras: list[str] | None = None) -> list[Episode]:
    """One :class:`Episode` per (episode, camera) that has masks, from features or from a mask store."""
    ds = open_lerobot(root, repo_id)
    cam_keys = list(ds.meta.camera_keys)
    if not cam_keys:
        raise DataSourceError(f"{root} has no camera features (observation.images.*)")
    short = {camera_short_name(k): k for k in cam_keys}
    if cameras:
        unknown = [c for c in cameras if camera_short_name(c) not in short]
        if unknown:
            raise DataSourceError(f"{root}: unknown cameras {unknown}; the dataset has {sorted(short)}")
        short = {camera_short_name(c): short[camera_short_name(c)] for c in cameras}
    store_path = Path(mask_store) if mask_store else Path(root) / MASK_STORE_DIRNAME
    store = MaskStore(store_path) if (store_path / "index.json").is_file() else None
    if mask_store and store is None:
        raise DataSourceError(f"mask store {mask_store} not found (no index.json)")
    feature_cams = {c for c in short if mask_feature_key(c) in ds.meta.features}
    frames = LeRobotFrames(ds)
    episodes: list[Episode] = []
    for ep, start, stop, task in episode_bounds(ds):
        for cam, key in short.items():
            from_store = store is not None and cam in store.cameras and store.has_episode(ep)
            if not from_store and cam not in feature_cams:
                continue

            def load(i: int, start: int = start, key: str = key, cam: str = cam, ep: int = ep,
                     from_store: bool = from_store) -> tuple[torch.Tensor, torch.Tensor]:
                item = frames[start + i]
                img = item[key].float()
                if img.dim() != 3:
                    raise DataSourceError(f"{key}: expected a [3, H, W] image, got {tuple(img.shape)}")
                if from_store:
                    mask = store.get(ep, i, cam)
                else:
                    mask = item[mask_feature_key(cam)].float().reshape(item[mask_feature_key(cam)].shape[-2:])
                if not bool(torch.isfinite(mask).all()) or not bool(torch.isfinite(img).all()):
                    what = "mask" if not bool(torch.isfinite(mask).all()) else "image"
                    raise DataSourceError(f"{root}: episode {ep} frame {i} camera {cam!r}: the {what} contains NaN or inf; "
                                          "fix or re-create that episode's masks (e.g. afp masks predict --overwrite)")
                return img, _resize_like(mask.float(), tuple(img.shape[-2:])).clamp(0, 1)

            episodes.append(Episode("lerobot", task or cam, f"episode_{ep:06d}/{cam}", stop - start, task, load,
                                    episode_index=ep, camera=cam))
    if not episodes:
        where = f"features {sorted(mask_feature_key(c) for c in short)} or a mask store at {store_path}"
        raise DataSourceError(f"{root}: no episode has masks (looked for {where})")
    return episodes


def read_source(root: str | Path, kind: str = "auto", **kw) -> list[Episode]:
    """Dispatch on ``kind`` (``auto``: a LeRobot dataset if ``meta/info.json`` exists, else the paper layout)."""
    if root is None:
        raise DataSourceError("no dataset root given (data.root)")
    if kind == "auto":
        kind = "lerobot" if is_lerobot_dataset(root) else "paper"
    if kind == "lerobot":
        return read_lerobot(root, **kw)
    if kind == "paper":
        return read_paper_layout(root)
    raise DataSourceError(f"unknown data source {kind!r}; choose auto, paper or lerobot")
