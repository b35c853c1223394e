"""Writing results: the paper's released-data layout, and afp mask stores.

Layout (what ``afp masker train`` reads)::

    <out>/<scenario>/<episode>/
        image/00000.png         the frame, RGB
        alpha/00000.png         merged continuous alpha (max over layers), 8-bit grey
        foreground/00000.png    image * alpha (premultiplied on black), RGB
        layers/<name>/00000.png each instance layer's alpha, 8-bit grey
        task_description.txt    the instruction
        annotation.json         layers, key frames, points, backends, source: enough to reproduce

An episode is written into a temporary sibling folder and swapped in with renames, under a lock that is
held across threads (two tabs on one server) and processes (two servers on one output folder), so a
reader never sees frames from two different saves mixed, and a crash leaves the previous save whole.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np
from PIL import Image

from afp.errors import UserError

_NAME_RE = re.compile(r"[^A-Za-z0-9._-]+")
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


class ExportError(UserError, RuntimeError):
    """The result cannot be written where or how it was asked."""


def safe_name(name: str, what: str = "name") -> str:
    """A file-system-safe single path component (no separators, no leading dots)."""
    cleaned = _NAME_RE.sub("_", str(name).strip()).strip("._")
    if not cleaned:
        raise ExportError(f"{what} {name!r} has no usable characters (use letters, digits, '.', '_' or '-')")
    return cleaned[:120]


@contextmanager
def output_lock(out_root: Path) -> Iterator[None]:
    """Serialise writers of one output folder: a thread lock, plus ``fcntl.flock`` across processes."""
    out_root.mkdir(parents=True, exist_ok=True)
    key = str(out_root.resolve())
    with _LOCKS_GUARD:
        lock = _LOCKS.setdefault(key, threading.Lock())
    with lock:
        fh = open(out_root / ".afp_annotate.lock", "a+")
        try:
            try:
                import fcntl

                fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            except ImportError:  # not POSIX: the thread lock still serialises one server
                pass
            yield
        finally:
            fh.close()


def to_u8(alpha: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(alpha, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def merge_layers(layers: Sequence[np.ndarray]) -> np.ndarray:
    """Soft union of instance layers: the per-pixel maximum (relevance of the most relevant instance)."""
    if not layers:
        raise ExportError("nothing to merge: no layers")
    return np.maximum.reduce([np.asarray(a, np.float32) for a in layers])


def export_episode(
    out_root: str | Path, scenario: str, episode: str, read_frame: Callable[[int], np.ndarray], n_frames: int,
    layers: Mapping[str, np.ndarray], instruction: str, metadata: Mapping, *, write_images: bool = True,
) -> Path:
    """Write one episode in the paper's layout (atomically, serialised). Returns the episode folder.

    ``layers``: layer name -> ``[n_frames, H, W]`` alpha in [0, 1].
    """
    out_root = Path(out_root)
    scen, epi = safe_name(scenario, "scenario"), safe_name(episode, "episode")
    if not layers:
        raise ExportError("no layers to save: add a layer and some points first")
    arrays = {safe_name(k, "layer name"): np.asarray(v, np.float32) for k, v in layers.items()}
    if len(arrays) != len(layers):
        raise ExportError(f"layer names collide once made file-safe: {list(layers)}")
    for name, a in arrays.items():
        if a.ndim != 3 or a.shape[0] != n_frames:
            raise ExportError(f"layer {name!r}: expected [{n_frames}, H, W], got {a.shape}")
        if not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
            raise ExportError(f"layer {name!r}: alpha must be finite and in [0, 1]")
    merged = merge_layers(list(arrays.values()))
    with output_lock(out_root):
        parent = out_root / scen
        parent.mkdir(parents=True, exist_ok=True)
        final = parent / epi
        tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{epi}.tmp-"))
        try:
            for sub in ("image", "alpha", "foreground"):
                (tmp / sub).mkdir()
            for name in arrays:
                (tmp / "layers" / name).mkdir(parents=True)
            for i in range(n_frames):
                fname = f"{i:05d}.png"
                img = read_frame(i)
                if img.shape[:2] != merged.shape[1:]:
                    raise ExportError(f"frame {i} is {img.shape[1]}x{img.shape[0]} but the masks are "
                                      f"{merged.shape[2]}x{merged.shape[1]}")
                if write_images:
                    Image.fromarray(img).save(tmp / "image" / fname)
                Image.fromarray(to_u8(merged[i]), mode="L").save(tmp / "alpha" / fname)
                fg = (img.astype(np.float32) * merged[i][..., None] + 0.5).astype(np.uint8)
                Image.fromarray(fg).save(tmp / "foreground" / fname)
                for name, a in arrays.items():
                    Image.fromarray(to_u8(a[i]), mode="L").save(tmp / "layers" / name / fname)
            (tmp / "task_description.txt").write_text(instruction.strip() + "\n", encoding="utf-8")
            meta = dict(metadata)
            meta.update({"scenario": scen, "episode": epi, "n_frames": n_frames, "layer_folders": list(arrays),
                         "alpha_encoding": "8-bit PNG, value/255; merged = max over layers"})
            (tmp / "annotation.json").write_text(json.dumps(meta, indent=2, default=str), encoding="utf-8")
            _fsync_tree(tmp)
            old = None
            if final.exists():
                old = parent / f".{epi}.old-{os.getpid()}-{threading.get_ident()}"
                os.replace(final, old)
            os.replace(tmp, final)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return final


def _fsync_tree(root: Path) -> None:
    for p in root.rglob("*"):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def write_mask_store(store_root: str | Path, episode_index: int, camera: str, masks: np.ndarray,
                     meta: Mapping | None = None) -> Path:
    """Write one camera of one episode into an afp mask store, keeping the episode's other cameras.

    ``MaskStore.write_episode`` replaces the whole episode file, so the cameras already stored for this
    episode are read back and written together with the new one.
    """
    import torch

    from afp.constants import camera_short_name
    from afp.mask_store import MaskStore, MaskStoreError

    store_root = Path(store_root)
    cam = camera_short_name(camera)
    m = torch.from_numpy(np.clip(np.asarray(masks, np.float32), 0.0, 1.0))
    with output_lock(store_root):
        store = MaskStore(store_root, create=True)
        tensors: dict[str, torch.Tensor] = {}
        if store.has_episode(episode_index):
            try:
                tensors = {k: v for k, v in store.read_episode(episode_index).items() if k != cam}
            except MaskStoreError:
                tensors = {}
            for k, v in tensors.items():
                if v.shape[0] != m.shape[0]:
                    raise ExportError(f"mask store episode {episode_index}: camera {k!r} has {v.shape[0]} frames, "
                                      f"this annotation has {m.shape[0]}")
        tensors[cam] = m
        store.write_episode(int(episode_index), tensors)
        if meta:
            store.set_meta(**{f"annotate.episode_{int(episode_index):06d}.{cam}": dict(meta)})
    return store.episode_path(episode_index)
