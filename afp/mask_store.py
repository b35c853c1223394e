"""A folder of safetensors files holding continuous relevance masks keyed by (episode, frame, camera).

Layout (one file per episode, so writers can resume by skipping finished episodes and a crash never
tears more than the episode being written)::

    STORE/
      index.json                     {"format": "afp-mask-store", "version": 1, "cameras": {...}, ...}
      episode_000012.safetensors     tensor "<camera>" of shape [n_frames, H, W], float16 in [0, 1]

``<camera>`` is the short camera name: the last part of the dataset key ``observation.images.<camera>``.
Frame ``f`` of tensor ``<camera>`` in episode ``e`` is the mask for that episode's ``frame_index == f``.

Reading is per frame: a file's safetensors header is parsed (and checked against the file's size) once,
then each :meth:`MaskStore.get` is one ``pread`` of that frame's bytes, so random access over a whole
dataset costs about what the dataset's own frame reads cost (a bounded LRU keeps the open files). Writes
go through :mod:`afp.atomic`: temporary file, fsync, rename, fsync of the folder.

Several writers may fill one store at once (``afp masks predict --shard I/N``, on one machine or on
several sharing a file system), each writing its own episodes. Two lock files make that safe:
``index.lock`` (exclusive ``flock``) serialises ``index.json`` updates, which re-read the index on disk
and merge into it, so no writer drops another's cameras or metadata; each write holds a shared lock on
``writers.lock`` from its temporary file to the rename, and a new writer removes the temporaries of
killed writers only under an exclusive lock there, so never a file that a live writer is filling.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import struct
from collections import OrderedDict
from pathlib import Path
from typing import Iterable, Mapping

import torch
from safetensors.torch import save_file

from afp.atomic import atomic_write_bytes, atomic_write_with, remove_stale_temps, storage_errors
from afp.constants import MASK_PREFIX, camera_short_name, is_mask_key, mask_feature_key  # noqa: F401 (public here too)
from afp.errors import UserError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: one writer at a time, as before
    fcntl = None  # type: ignore[assignment]

FORMAT = "afp-mask-store"
VERSION = 1
_EPISODE_RE = re.compile(r"^episode_(\d{6})\.safetensors$")
_DTYPES = {"F16": torch.float16, "BF16": torch.bfloat16, "F32": torch.float32}
#: What a killed writer leaves in the store folder (see :func:`afp.atomic.atomic_write_with`).
# ".tmp": safetensors' save_file (Rust) writes a ".tmpXXXXXX" beside its target first; a kill can leave it.
STALE_PREFIXES = (".episode_", ".index.json.", ".tmp")


class MaskStoreError(UserError, RuntimeError):
    """A mask store is missing, corrupt or does not match what was asked of it."""


class CameraNameClash(UserError, ValueError):
    """Two dataset cameras map to one mask key, so their masks would silently overwrite each other."""


def short_camera_names(keys: Iterable[str]) -> dict[str, str]:
    """``{key: short name}`` for a set of camera keys, refusing two keys that share a short name.

    ``observation.images.top.rgb`` and ``observation.images.wrist.rgb`` would both become ``rgb``; the same
    key given twice (or a full key and its own short name) is fine.
    """
    out: dict[str, str] = {}
    owner: dict[str, str] = {}
    for key in keys:
        name = camera_short_name(key)
        other = owner.get(name)
        if other is not None and other != key and name not in (other, key):
            raise CameraNameClash(
                f"cameras {other!r} and {key!r} both map to the mask key {name!r} (the last part of the key); "
                "rename one camera so the last parts of their keys differ"
            )
        owner.setdefault(name, key)
        out[key] = name
    return out


class _EpisodeFile:
    """One episode file opened for per-frame reads: its header parsed and checked, the file kept open."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.fd = os.open(path, os.O_RDONLY)
        except OSError as e:
            raise MaskStoreError(f"{path} is unreadable: {e.strerror}") from e
        try:
            self.tensors = self._read_header()
        except BaseException:
            os.close(self.fd)
            raise

    def _corrupt(self, why: str) -> MaskStoreError:
        return MaskStoreError(f"{self.path} is corrupt or truncated ({why}); delete it and write the episode again "
                              "(`afp masks predict` skips finished episodes)")

    def _read_header(self) -> dict[str, tuple[torch.dtype, int, tuple[int, int, int]]]:
        size = os.fstat(self.fd).st_size
        head = os.pread(self.fd, 8, 0)
        if len(head) < 8:
            raise self._corrupt(f"{size} bytes, no safetensors header")
        (n,) = struct.unpack("<Q", head)
        if n > min(size - 8, 100_000_000):
            raise self._corrupt("header length beyond the end of the file")
        try:
            header = json.loads(os.pread(self.fd, n, 8))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise self._corrupt(f"unreadable header: {e}") from e
        if not isinstance(header, dict):
            raise self._corrupt("header is not a JSON object")
        out = {}
        for name, info in header.items():
            if name == "__metadata__":
                continue
            try:
                dtype, shape, (start, end) = _DTYPES[info["dtype"]], tuple(info["shape"]), info["data_offsets"]
            except (KeyError, TypeError, ValueError) as e:
                raise self._corrupt(f"tensor {name!r} has dtype/shape {info.get('dtype') if isinstance(info, dict) else info!r},"
                                    " expected float16 [n_frames, H, W]") from e
            if len(shape) != 3:
                raise self._corrupt(f"tensor {name!r} has shape {list(shape)}, expected [n_frames, H, W]")
            if end - start != shape[0] * shape[1] * shape[2] * dtype.itemsize:
                raise self._corrupt(f"tensor {name!r}: byte range does not fit its shape")
            if 8 + n + end > size:
                raise self._corrupt(f"tensor {name!r} ends at byte {8 + n + end} but the file has {size}")
            out[name] = (dtype, 8 + n + start, shape)  # type: ignore[assignment]
        return out

    def frame(self, name: str, frame: int) -> torch.Tensor:
        dtype, offset, (_, h, w) = self.tensors[name]
        nbytes = h * w * dtype.itemsize
        data = os.pread(self.fd, nbytes, offset + frame * nbytes)
        if len(data) != nbytes:
            raise self._corrupt("file shrank while being read")
        return torch.frombuffer(bytearray(data), dtype=dtype).view(h, w).float()

    def all(self, name: str) -> torch.Tensor:
        dtype, offset, shape = self.tensors[name]
        nbytes = shape[0] * shape[1] * shape[2] * dtype.itemsize
        data = os.pread(self.fd, nbytes, offset) if nbytes else b""
        if len(data) != nbytes:
            raise self._corrupt("file shrank while being read")
        return torch.frombuffer(bytearray(data), dtype=dtype).view(shape).float() if nbytes else torch.zeros(shape)

    def close(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass


class MaskStore:
    """Read and write a mask store. Reads are per frame; up to ``open_files`` episode files stay open (LRU).

    ``create=True`` (the single writer) also removes temporary files left by a writer that was killed.
    """

    def __init__(self, root: str | os.PathLike[str], *, create: bool = False, open_files: int = 64) -> None:
        self.root = Path(root)
        index = self.root / "index.json"
        self._files: OrderedDict[int, _EpisodeFile] = OrderedDict()
        self._open_files = max(1, int(open_files))
        if create:
            with storage_errors(self.root, "create the mask store"):
                self.root.mkdir(parents=True, exist_ok=True)
            self._remove_stale_temps()
            with self._index_lock():
                if not index.exists():
                    self._index = {"format": FORMAT, "version": VERSION, "cameras": {}, "meta": {}}
                    with self._writing():
                        atomic_write_bytes(index, json.dumps(self._index, indent=2).encode())
        if not index.exists():
            raise MaskStoreError(f"{self.root} is not a mask store (no index.json); create one with MaskStore(path, create=True)")
        try:
            self._index = json.loads(index.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise MaskStoreError(f"{index} is not valid JSON: {e}") from e
        if not isinstance(self._index, dict) or self._index.get("format") != FORMAT:
            self._index = self._index if isinstance(self._index, dict) else {}
            raise MaskStoreError(f"{index} is not an afp mask store index (format={self._index.get('format')!r})")

    # -- metadata -------------------------------------------------------------------------------------
    @property
    def cameras(self) -> dict[str, list[int]]:
        """Short camera name -> [H, W] of its masks."""
        return dict(self._index["cameras"])

    @property
    def meta(self) -> dict:
        return dict(self._index.get("meta", {}))

    def set_meta(self, **meta: object) -> None:
        self._index.setdefault("meta", {}).update(meta)
        self._write_index()

    @contextlib.contextmanager
    def _lock(self, name: str, how: int):
        """``flock(how)`` on ``STORE/<name>`` for the body; released when its descriptor closes."""
        if fcntl is None:
            yield True
            return
        with storage_errors(self.root / name, "lock"):
            fd = os.open(self.root / name, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, how)
            except BlockingIOError:
                yield False
                return
            yield True
        finally:
            os.close(fd)

    def _remove_stale_temps(self) -> None:
        """Remove killed writers' temporaries, unless another writer is in the middle of a write."""
        with self._lock("writers.lock", fcntl.LOCK_EX | fcntl.LOCK_NB if fcntl else 0) as alone:
            if alone:
                remove_stale_temps(self.root, STALE_PREFIXES)

    def _index_lock(self):
        """Exclusive lock around a read-merge-write of ``index.json``."""
        return self._lock("index.lock", fcntl.LOCK_EX if fcntl else 0)

    def _writing(self):
        """Shared lock held while a temporary file exists, so a starting writer does not delete it."""
        return self._lock("writers.lock", fcntl.LOCK_SH if fcntl else 0)

    def _write_index(self) -> None:
        """Merge this writer's cameras and metadata into the index on disk (other writers may have added theirs)."""
        path = self.root / "index.json"
        with self._index_lock():
            try:
                disk = json.loads(path.read_text())
            except (OSError, ValueError):
                disk = {}
            if isinstance(disk, dict) and disk.get("format") == FORMAT:
                cameras = dict(disk.get("cameras", {}))
                for name, size in self._index["cameras"].items():
                    if name in cameras and list(cameras[name]) != list(size):
                        raise MaskStoreError(f"camera {name!r}: size {list(size)} != {list(cameras[name])}, written to "
                                             f"{self.root} by another writer; every writer of a store needs the same cameras")
                    cameras[name] = size
                self._index = {**disk, **{k: v for k, v in self._index.items() if k not in ("cameras", "meta")},
                               "cameras": cameras, "meta": {**disk.get("meta", {}), **self._index.get("meta", {})}}
            with self._writing():
                atomic_write_bytes(path, json.dumps(self._index, indent=2).encode())

    def episodes(self) -> list[int]:
        out = []
        for p in self.root.iterdir():
            m = _EPISODE_RE.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def episode_path(self, episode: int) -> Path:
        return self.root / f"episode_{int(episode):06d}.safetensors"

    def has_episode(self, episode: int) -> bool:
        return self.episode_path(episode).exists()

    def episode_shapes(self, episode: int) -> dict[str, tuple[int, int, int]]:
        """``{camera: (n_frames, H, W)}`` from the episode file's header (checked against its size), no data read."""
        return {name: tuple(info[2]) for name, info in self._file(int(episode)).tensors.items()}  # type: ignore[misc]

    # -- writing --------------------------------------------------------------------------------------
    def write_episode(self, episode: int, masks: Mapping[str, torch.Tensor]) -> None:
        """Write all frames of one episode: ``{camera: [n_frames, H, W]}`` floats in [0, 1]. Atomic."""
        if not masks:
            raise MaskStoreError(f"episode {episode}: no cameras given")
        tensors: dict[str, torch.Tensor] = {}
        n_frames = None
        names = short_camera_names(masks)
        for cam, m in masks.items():
            name = names[cam]
            m = torch.as_tensor(m)
            if m.dim() == 4 and m.shape[1] == 1:
                m = m[:, 0]
            if m.dim() != 3:
                raise MaskStoreError(f"episode {episode} camera {name!r}: expected [n_frames, H, W], got {tuple(m.shape)}")
            m = m.float()
            if not torch.isfinite(m).all():
                raise MaskStoreError(f"episode {episode} camera {name!r}: mask has NaN or inf values")
            if m.numel() and (m.min() < 0 or m.max() > 1):
                raise MaskStoreError(
                    f"episode {episode} camera {name!r}: mask values must be in [0, 1], got [{m.min():.3g}, {m.max():.3g}]"
                )
            if m.shape[0] == 0:
                raise MaskStoreError(f"episode {episode} camera {name!r}: zero frames; an episode's masks need one per frame")
            if n_frames is None:
                n_frames = m.shape[0]
            elif m.shape[0] != n_frames:
                raise MaskStoreError(f"episode {episode}: cameras have different frame counts ({n_frames} vs {m.shape[0]})")
            known = self._index["cameras"].get(name)
            if known is not None and list(m.shape[1:]) != known:
                raise MaskStoreError(f"episode {episode} camera {name!r}: size {list(m.shape[1:])} != store's {known}")
            tensors[name] = m.to(torch.float16).contiguous()
        changed = False
        for name, t in tensors.items():
            if name not in self._index["cameras"]:
                self._index["cameras"][name] = list(t.shape[1:])
                changed = True
        if changed:
            self._write_index()
        path = self.episode_path(episode)
        meta = {"episode": str(int(episode)), "n_frames": str(n_frames)}
        with self._writing():
            atomic_write_with(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))
        self._forget(int(episode))

    # -- reading --------------------------------------------------------------------------------------
    def _forget(self, episode: int) -> None:
        f = self._files.pop(episode, None)
        if f is not None:
            f.close()

    def _file(self, episode: int) -> _EpisodeFile:
        f = self._files.get(episode)  # (inherited by forked loader workers: pread shares no file offset)
        if f is not None:
            self._files.move_to_end(episode)
            return f
        path = self.episode_path(episode)
        if not path.exists():
            raise MaskStoreError(f"mask store {self.root} has no masks for episode {episode}: it is incomplete or was "
                                 "made for another dataset; run `afp masks predict` for this dataset")
        f = _EpisodeFile(path)
        self._files[episode] = f
        while len(self._files) > self._open_files:
            self._files.popitem(last=False)[1].close()
        return f

    def read_episode(self, episode: int) -> dict[str, torch.Tensor]:
        """``{camera: [n_frames, H, W] float32}`` for one episode."""
        f = self._file(int(episode))
        return {name: f.all(name) for name in f.tensors}

    def get(self, episode: int, frame: int, camera: str) -> torch.Tensor:
        """The ``[H, W]`` float32 mask of one frame and camera (one read of that frame's bytes)."""
        f = self._file(int(episode))
        name = camera_short_name(camera)
        if name not in f.tensors:
            raise MaskStoreError(f"episode {episode} has no masks for camera {name!r} (has {sorted(f.tensors)})")
        n = f.tensors[name][2][0]
        if not 0 <= int(frame) < n:
            raise MaskStoreError(f"episode {episode} camera {name!r}: frame {frame} out of range (0..{n - 1}); the "
                                 "store was made for another dataset or episode length")
        return f.frame(name, int(frame))

    def check_matches(self, episode_lengths: Mapping[int, int], cameras: Iterable[str]) -> None:
        """Refuse a store made for another dataset: every episode must exist with its frame count per camera.

        One header read per episode file (no mask data), so it is cheap enough to run before training.
        """
        names = sorted(set(short_camera_names(cameras).values()))
        problems: list[str] = []
        for ep, n in sorted(episode_lengths.items()):
            if not self.has_episode(ep):
                problems.append(f"episode {ep} missing")
                continue
            f = self._file(int(ep))
            for name in names:
                if name not in f.tensors:
                    problems.append(f"episode {ep} has no camera {name!r}")
                elif f.tensors[name][2][0] != n:
                    problems.append(f"episode {ep} camera {name!r} has {f.tensors[name][2][0]} frames, the dataset {n}")
            if len(problems) >= 3:
                break
        if problems:
            raise MaskStoreError(f"mask store {self.root} does not match the dataset ({'; '.join(problems[:3])}); "
                                 "it was made for another dataset: run `afp masks predict` for this one")

    def iter_items(self) -> Iterable[tuple[int, str, torch.Tensor]]:
        for ep in self.episodes():
            for cam, t in self.read_episode(ep).items():
                yield ep, cam, t

    def close(self) -> None:
        """Close the episode files kept open for reading."""
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def __getstate__(self) -> dict:
        """Pickled (spawned loader workers) without the open files; they reopen on first read."""
        state = self.__dict__.copy()
        state["_files"] = OrderedDict()
        return state
