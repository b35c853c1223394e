"""Batch prediction over a LeRobot dataset into a mask store (``afp masks predict``).

Every episode and camera is cut into ``T``-frame windows (the last one shifted back to end at the
episode's last frame), windows are batched through the masker at short side ``short_side``, and the
masks are resized back to the camera's resolution so ``afp finetune --masks`` pools them with the same
image fit as the frames. One store file per episode, written atomically: a rerun skips finished
episodes (``overwrite=False``), so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from afp.constants import MASK_STORE_DIRNAME, camera_short_name, is_mask_key, mask_feature_key
from afp.errors import OutputExistsError
from afp.mask_store import MaskStore
from afp.masker.checkpoint import MaskerCheckpointError, load_masker
from afp.masker.data import resize_short_side, window_indices
from afp.masker.sources import DataSourceError, episode_bounds, open_lerobot
from afp.masker.text import CachedTextEncoder, build_text_encoder


@dataclass
class PredictResult:
    store: Path
    episodes_written: list[int]
    episodes_skipped: list[int]
    frames: int
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


class MaskPredictor:
    """A loaded masker + text encoder that turns frame sequences into masks at their own resolution."""

    def __init__(self, checkpoint: str | Path, *, device: str = "cpu", short_side: int | None = None,
                 batch_size: int = 8, text_encoder: str | None = None) -> None:
        self.model, self.meta = load_masker(checkpoint, device=device)
        cfg = self.model.config
        self.device, self.batch_size = device, batch_size
        self.num_frames = cfg.num_frames
        train = self.meta.get("train") or {}
        self.short_side = short_side or int((train.get("data") or {}).get("short_side", 224))
        name = text_encoder or cfg.text_encoder
        self.text = CachedTextEncoder(build_text_encoder(name))
        if self.text.dim != cfg.text_dim:
            raise MaskerCheckpointError(f"text encoder {name!r} gives {self.text.dim}-d embeddings; the checkpoint expects {cfg.text_dim}")
        self.default_prompt = cfg.default_prompt

    @torch.no_grad()
    def predict_frames(self, frames: torch.Tensor, instruction: str | None) -> torch.Tensor:
        """``frames [N, 3, H, W]`` in [0, 1] (one camera, one episode, in order) -> masks ``[N, H, W]``."""
        n, _, h, w = frames.shape
        small = resize_short_side(frames.float(), self.short_side)
        windows = window_indices(n, self.num_frames)
        prompt = instruction or self.default_prompt
        emb = self.text.encode([prompt]).to(self.device)
        has = torch.tensor([1.0 if instruction else 0.0], device=self.device)
        out = torch.zeros(n, h, w)
        for b0 in range(0, len(windows), self.batch_size):
            chunk = windows[b0 : b0 + self.batch_size]
            x = torch.stack([small[idx] for idx, _ in chunk]).to(self.device)
            pred = self.model.predict(x, emb.expand(len(chunk), -1), has.expand(len(chunk)))
            pred = F.interpolate(pred.flatten(0, 1)[:, None], size=(h, w), mode="bilinear", align_corners=False)
            pred = pred.view(len(chunk), self.num_frames, h, w).clamp(0, 1).cpu()
            for (idx, keep), p in zip(chunk, pred):
                for pos in range(keep, len(idx)):
                    out[idx[pos]] = p[pos]
        return out


def _episode_frames(dataset, start: int, stop: int, keys: list[str]) -> dict[str, torch.Tensor]:
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for i in range(start, stop):
        item = dataset[i]
        for k in keys:
            cols[k].append(item[k].float())
    return {k: torch.stack(v) for k, v in cols.items()}


def predict_dataset(checkpoint: str | Path, dataset_root: str | Path, out: str | Path | None = None, *,
                    repo_id: str | None = None, cameras: list[str] | None = None, episodes: list[int] | None = None,
                    batch_size: int = 8, short_side: int | None = None, device: str = "cpu",
                    overwrite: bool = False, progress: bool = True, console=None) -> PredictResult:
    """Write masks for every (selected) episode and camera of a LeRobot dataset into a mask store."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = console or Console()
    ds = open_lerobot(dataset_root, repo_id)
    keys = list(ds.meta.camera_keys)
    if cameras:
        wanted = {camera_short_name(c) for c in cameras}
        unknown = wanted - {camera_short_name(k) for k in keys}
        if unknown:
            raise DataSourceError(f"unknown cameras {sorted(unknown)}; the dataset has {sorted(camera_short_name(k) for k in keys)}")
        keys = [k for k in keys if camera_short_name(k) in wanted]
    if not keys:
        raise DataSourceError(f"{dataset_root} has no camera features (observation.images.*)")
    bounds = episode_bounds(ds)
    if episodes is not None:
        have = {b[0] for b in bounds}
        missing = sorted(set(episodes) - have)
        if missing:
            raise DataSourceError(f"episodes {missing} are not in {dataset_root} (it has {len(have)} episodes)")
        bounds = [b for b in bounds if b[0] in set(episodes)]
    store_path = Path(out) if out else Path(dataset_root) / MASK_STORE_DIRNAME
    predictor = MaskPredictor(checkpoint, device=device, short_side=short_side, batch_size=batch_size)
    store = MaskStore(store_path, create=True)
    store.set_meta(model=str(Path(checkpoint).resolve()), text_encoder=predictor.text.name,
                   num_frames=predictor.num_frames, short_side=predictor.short_side,
                   dataset=str(Path(dataset_root).resolve()))
    written, skipped, frames = [], [], 0
    seconds = 0.0
    todo = [b for b in bounds if overwrite or not store.has_episode(b[0])]
    skipped = [b[0] for b in bounds if b not in todo]
    if skipped:
        console.print(f"skipping {len(skipped)} episode(s) already in {store_path}")
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), console=console, disable=not progress) as prog:
        task = prog.add_task("predict masks", total=sum(b[2] - b[1] for b in todo) * len(keys), info="")
        for ep, start, stop, instruction in todo:
            cols = _episode_frames(ds, start, stop, keys)
            t0 = time.perf_counter()
            masks = {}
            for k in keys:
                masks[camera_short_name(k)] = predictor.predict_frames(cols[k], instruction)
                prog.advance(task, stop - start)
            seconds += time.perf_counter() - t0
            frames += (stop - start) * len(keys)
            store.write_episode(ep, masks)
            written.append(ep)
            prog.update(task, info=f"episode {ep}: {frames / max(seconds, 1e-9):.1f} frames/s")
    result = PredictResult(store_path, written, skipped, frames, seconds)
    if frames:
        console.print(f"wrote {len(written)} episode(s), {frames} frames to {store_path}: "
                      f"{result.frames_per_second:.1f} frames/s (model time, decoding excluded)")
    else:
        console.print(f"nothing to do: all {len(skipped)} episode(s) are already in {store_path}")
    return result


def write_masks_into_dataset(dataset_root: str | Path, store_path: str | Path, out_root: str | Path, *,
                             repo_id: str | None = None, progress: bool = True) -> Path:
    """Copy a LeRobot dataset to ``out_root`` with the store's masks as ``observation.afp_mask.<cam>`` features.

    Frames are copied through ``LeRobotDataset.add_frame`` (images re-encoded as the source stores them),
    so the copy is an ordinary v3 dataset. Mask features are float32 ``(1, H, W)`` at the store's size.
    """
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from rich.progress import Progress

    src = open_lerobot(dataset_root, repo_id)
    store = MaskStore(store_path)
    out_root = Path(out_root)
    if out_root.exists():
        raise OutputExistsError(f"{out_root} already exists; choose a new folder for the dataset copy")
    skip = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    feats = {k: dict(v) for k, v in src.meta.features.items() if k not in skip}
    cams = {camera_short_name(k): k for k in src.meta.camera_keys}
    for cam, (h, w) in store.cameras.items():
        if cam not in cams:
            raise DataSourceError(f"mask store camera {cam!r} is not a camera of {dataset_root} ({sorted(cams)})")
        feats[mask_feature_key(cam)] = {"dtype": "float32", "shape": (1, h, w), "names": None}
    for v in feats.values():
        v["shape"] = tuple(v["shape"])
    dst = LeRobotDataset.create(repo_id or f"local/{out_root.name}", fps=src.fps, features=feats, root=out_root,
                                robot_type=src.meta.robot_type, use_videos=bool(src.meta.video_keys))
    bounds = episode_bounds(src)
    for ep, _, _, _ in bounds:
        if not store.has_episode(ep):
            raise DataSourceError(f"mask store {store_path} has no masks for episode {ep}; run afp masks predict first")
    with Progress(disable=not progress) as prog:
        task = prog.add_task("copy dataset with masks", total=sum(b[2] - b[1] for b in bounds))
        for ep, start, stop, task_text in bounds:
            for i in range(start, stop):
                item = src[i]
                frame: dict = {"task": item.get("task", task_text)}
                for k, spec in feats.items():
                    if is_mask_key(k):
                        frame[k] = store.get(ep, i - start, camera_short_name(k)).numpy().astype(np.float32)[None]
                    elif spec["dtype"] in ("image", "video"):
                        img = item[k]
                        frame[k] = (img.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy()
                    else:
                        frame[k] = item[k].numpy() if isinstance(item[k], torch.Tensor) else item[k]
                dst.add_frame(frame)
                prog.advance(task)
            dst.save_episode()
    dst.finalize()
    return out_root
