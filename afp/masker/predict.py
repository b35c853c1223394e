"""Batch prediction over a LeRobot dataset into a mask store (``afp masks predict``).

Every episode and camera is cut into ``T``-frame windows (the last one shifted back to end at the
episode's last frame), windows are batched through the masker at short side ``short_side``, and the
masks are resized back to the camera's resolution so ``afp finetune --masks`` pools them with the same
image fit as the frames. One store file per episode, written atomically: a rerun skips finished
episodes (``overwrite=False``; a file that is damaged or has the wrong frames or cameras is redone), so an
interrupted run resumes where it stopped.

``shard=(I, N)`` predicts only the episodes whose index ``% N == I``: N processes (or machines sharing a
file system) fill one store at once, each writing only its own episodes' files (the store merges their
index updates under a lock). An episode's masks depend on its frames and the checkpoint only, so the
store equals a one-process run's, file for file. A shard refuses a store begun with another checkpoint;
each shard reports what is still missing when it ends, and :func:`verify_store` (``afp masks verify``)
checks that every episode is there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from afp.atomic import sha256_file
from afp.constants import MASK_STORE_DIRNAME, camera_short_name, is_mask_key, mask_feature_key
from afp.errors import OutputExistsError, UserError
from afp.mask_store import MaskStore, MaskStoreError
from afp.masker.checkpoint import MODEL_FILE, MaskerCheckpointError, checkpoint_dir, load_masker
from afp.masker.data import resize_short_side, window_indices
from afp.masker.sources import DataSourceError, episode_bounds, open_lerobot, read_frame
from afp.masker.text import CachedTextEncoder, build_text_encoder


class ShardError(UserError, ValueError):
    """A ``--shard`` value that does not name one of N shards."""


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``0 <= I < N``: this process takes the episodes with index % N == I."""
    parts = str(text).strip().split("/")
    try:
        i, n = (int(p) for p in parts)
    except ValueError:
        raise ShardError(f"--shard {text!r} is not I/N (two integers, e.g. 0/4 for the first of 4 shards)") from None
    if n < 1 or not 0 <= i < n:
        raise ShardError(f"--shard {text!r}: need N >= 1 and 0 <= I < N (shards of N=4 are 0/4, 1/4, 2/4, 3/4)")
    return i, n


@dataclass
class PredictResult:
    store: Path
    episodes_written: list[int]
    episodes_skipped: list[int]
    frames: int
    seconds: float
    #: Episodes of the dataset (all shards) absent or damaged in the store when this run ended.
    missing: list[int] = field(default_factory=list)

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
        item = read_frame(dataset, i)
        for k in keys:
            cols[k].append(item[k].float())
    return {k: torch.stack(v) for k, v in cols.items()}


def _intact(store: MaskStore, episode: int, n_frames: int, cameras: list[str]) -> bool:
    """The episode's file is readable and holds ``n_frames`` masks for each of ``cameras``."""
    if not store.has_episode(episode):
        return False
    try:
        shapes = store.episode_shapes(episode)
    except MaskStoreError:
        return False
    return all(c in shapes and shapes[c][0] == n_frames for c in cameras)


def predict_dataset(checkpoint: str | Path, dataset_root: str | Path, out: str | Path | None = None, *,
                    repo_id: str | None = None, cameras: list[str] | None = None, episodes: list[int] | None = None,
                    batch_size: int = 8, short_side: int | None = None, device: str = "cpu",
                    overwrite: bool = False, progress: bool = True, console=None,
                    shard: tuple[int, int] | str | None = None) -> PredictResult:
    """Write masks for every (selected) episode and camera of a LeRobot dataset into a mask store.

    ``shard=(I, N)`` (or ``"I/N"``) writes only the episodes with index % N == I; N such runs may share
    one store at the same time.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = console or Console()
    if isinstance(shard, str):
        shard = parse_shard(shard)
    elif shard is not None:
        shard = parse_shard(f"{shard[0]}/{shard[1]}")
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
    all_bounds = bounds
    if shard is not None:
        bounds = [b for b in bounds if b[0] % shard[1] == shard[0]]
    store_path = Path(out) if out else Path(dataset_root) / MASK_STORE_DIRNAME
    predictor = MaskPredictor(checkpoint, device=device, short_side=short_side, batch_size=batch_size)
    store = MaskStore(store_path, create=True)
    meta = {"model": str(Path(checkpoint).resolve()), "model_sha256": sha256_file(checkpoint_dir(checkpoint) / MODEL_FILE),
            "text_encoder": predictor.text.name, "num_frames": predictor.num_frames, "short_side": predictor.short_side}
    if shard is not None and not overwrite and store.episodes():
        # Shards (possibly on other machines, with other paths) must all predict with the same masker.
        old = store.meta
        clash = {k: (old[k], v) for k, v in meta.items() if k != "model" and k in old and old[k] != v}
        if clash:
            raise MaskStoreError(f"{store_path} holds masks from another masker setup {clash} (store, this run); "
                                 "run every shard with the same --model and --short-side, or use a new --out")
    store.set_meta(**meta, dataset=str(Path(dataset_root).resolve()))
    written, skipped, frames = [], [], 0
    seconds = 0.0
    names = [camera_short_name(k) for k in keys]
    todo = [b for b in bounds if overwrite or not _intact(store, b[0], b[2] - b[1], names)]
    skipped = [b[0] for b in bounds if b not in todo]
    redo = [b[0] for b in todo if not overwrite and store.has_episode(b[0])]
    if skipped:
        console.print(f"skipping {len(skipped)} episode(s) already in {store_path}")
    if redo:
        console.print(f"redoing {len(redo)} damaged or incomplete episode file(s): {redo[:10]}")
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
    missing = [b[0] for b in all_bounds if not _intact(store, b[0], b[2] - b[1], names)]
    store.close()
    result = PredictResult(store_path, written, skipped, frames, seconds, missing)
    part = f" (shard {shard[0]}/{shard[1]}: {len(bounds)} of {len(all_bounds)} episodes)" if shard else ""
    if frames:
        console.print(f"wrote {len(written)} episode(s), {frames} frames to {store_path}{part}: "
                      f"{result.frames_per_second:.1f} frames/s (model time, decoding excluded)")
    else:
        console.print(f"nothing to do{part}: all {len(skipped)} episode(s) are already in {store_path}")
    if missing:
        console.print(f"{len(missing)} of {len(all_bounds)} episodes not (intact) in the store yet (other shards running "
                      f"or not started): {missing[:10]}; `afp masks verify` checks the store once all shards are done")
    elif shard is not None:
        console.print(f"store complete: all {len(all_bounds)} episodes present")
    return result


@dataclass
class VerifyResult:
    store: Path
    episodes: int
    cameras: dict[str, list[int]]
    frames: int


def verify_store(store_path: str | Path, dataset_root: str | Path, *, repo_id: str | None = None,
                 cameras: list[str] | None = None) -> VerifyResult:
    """Check that the store holds an intact file for every episode of the dataset, with every camera's frames.

    Raises :class:`MaskStoreError` naming the missing and damaged episodes (rerun ``afp masks predict``
    with the same arguments: it redoes exactly those).
    """
    ds = open_lerobot(dataset_root, repo_id)
    store = MaskStore(store_path)
    names = sorted({camera_short_name(c) for c in cameras} if cameras else {camera_short_name(k) for k in ds.meta.camera_keys})
    unknown = sorted(set(names) - set(store.cameras))
    if unknown:
        raise MaskStoreError(f"{store_path} has no masks for cameras {unknown} (it has {sorted(store.cameras)})")
    bounds = episode_bounds(ds)
    missing = [ep for ep, _, _, _ in bounds if not store.has_episode(ep)]
    damaged = [ep for ep, a, b, _ in bounds if ep not in missing and not _intact(store, ep, b - a, names)]
    store.close()
    if missing or damaged:
        raise MaskStoreError(f"{store_path} is incomplete: {len(missing)} of {len(bounds)} episodes missing {missing[:10]}, "
                             f"{len(damaged)} damaged or with the wrong frames {damaged[:10]}; rerun afp masks predict "
                             "(every shard) with the same arguments to fill them in")
    return VerifyResult(Path(store_path), len(bounds), {n: store.cameras[n] for n in names},
                        sum(b - a for _, a, b, _ in bounds))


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
