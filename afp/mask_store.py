"""A folder of safetensors files holding continuous relevance masks keyed by (episode, frame, camera).

Layout (one file per episode, so writers can resume by skipping finished episodes and a crash never
tears more than the episode being written)::

    STORE/
      index.json                     {"format": "afp-mask-store", "version": 1, "cameras": {...}, ...}
      episode_000012.safetensors     tensor "<camera>" of shape [n_frames, H, W], float16 in [0, 1]

``<camera>`` is the short camera name: the last part of the dataset key ``observation.images.<camera>``.
Frame ``f`` of tensor ``<camera>`` in episode ``e`` is the mask for that episode's ``frame_index == f``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Iterable, Mapping

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from afp.atomic import atomic_write_bytes
from afp.errors import UserError

FORMAT = "afp-mask-store"
VERSION = 1
_EPISODE_RE = re.compile(r"^episode_(\d{6})\.safetensors$")


class MaskStoreError(UserError, RuntimeError):
    """A mask store is missing, corrupt or does not match what was asked of it."""


class CameraNameClash(UserError, ValueError):
    """Two dataset cameras map to one mask key, so their masks would silently overwrite each other."""


def camera_short_name(key: str) -> str:
    """``observation.images.top`` -> ``top`` (a bare name is returned unchanged)."""
    return key.rsplit(".", 1)[-1]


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


def mask_feature_key(camera: str) -> str:
    """The LeRobot dataset feature that holds a camera's mask: ``observation.afp_mask.<camera>``."""
    return f"observation.afp_mask.{camera_short_name(camera)}"


class MaskStore:
    """Read and write a mask store. Reading caches one episode at a time (training reads in order)."""

    def __init__(self, root: str | os.PathLike[str], *, create: bool = False) -> None:
        self.root = Path(root)
        index = self.root / "index.json"
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
            if not index.exists():
                self._index = {"format": FORMAT, "version": VERSION, "cameras": {}, "meta": {}}
                self._write_index()
        if not index.exists():
            raise MaskStoreError(f"{self.root} is not a mask store (no index.json); create one with MaskStore(path, create=True)")
        try:
            self._index = json.loads(index.read_text())
        except json.JSONDecodeError as e:
            raise MaskStoreError(f"{index} is not valid JSON: {e}") from e
        if self._index.get("format") != FORMAT:
            raise MaskStoreError(f"{index} is not an afp mask store index (format={self._index.get('format')!r})")
        self._cache: tuple[int, dict[str, torch.Tensor]] | None = None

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

    def _write_index(self) -> None:
        atomic_write_bytes(self.root / "index.json", json.dumps(self._index, indent=2).encode())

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
        fd, tmp = tempfile.mkstemp(dir=self.root, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            save_file(tensors, tmp, metadata={"episode": str(int(episode)), "n_frames": str(n_frames)})
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        if self._cache and self._cache[0] == episode:
            self._cache = None

    # -- reading --------------------------------------------------------------------------------------
    def read_episode(self, episode: int) -> dict[str, torch.Tensor]:
        """``{camera: [n_frames, H, W] float32}`` for one episode."""
        if self._cache and self._cache[0] == episode:
            return self._cache[1]
        path = self.episode_path(episode)
        if not path.exists():
            raise MaskStoreError(f"mask store {self.root} has no masks for episode {episode}")
        try:
            data = {k: v.float() for k, v in load_file(str(path)).items()}
        except (SafetensorError, OSError, ValueError) as e:
            raise MaskStoreError(f"{path} is corrupt or unreadable: {e}") from e
        self._cache = (episode, data)
        return data

    def get(self, episode: int, frame: int, camera: str) -> torch.Tensor:
        """The ``[H, W]`` mask of one frame and camera."""
        data = self.read_episode(int(episode))
        name = camera_short_name(camera)
        if name not in data:
            raise MaskStoreError(f"episode {episode} has no masks for camera {name!r} (has {sorted(data)})")
        t = data[name]
        if not 0 <= int(frame) < t.shape[0]:
            raise MaskStoreError(f"episode {episode} camera {name!r}: frame {frame} out of range (0..{t.shape[0] - 1})")
        return t[int(frame)]

    def iter_items(self) -> Iterable[tuple[int, str, torch.Tensor]]:
        for ep in self.episodes():
            for cam, t in self.read_episode(ep).items():
                yield ep, cam, t
