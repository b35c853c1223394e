"""Motus's inputs from a LeRobot batch: cameras packed into one frame, normalised state/actions, text.

Motus sees one image per time step: its datasets stitch the head camera over the top two thirds and up
to two wrist cameras side by side below (``load_concatenated_view``), each resized with centred black
padding (``resize_with_padding``). :func:`pack_layout` and :func:`fit_into` do the same in token cells of
the first latent frame (32 pixels: the Wan2.2 VAE's 16x, then 2 x 2 patches), so every camera is a
sub-rectangle of the token grid and its mask is fitted exactly like its pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F

from afp.kit import ImageFit

CELL_PX = 32  # Wan2.2 VAE 16x, then 2 x 2 patches
IMAGE_PREFIX = "observation.images."
NORMALIZATIONS = ("mean_std", "min_max", "none")


@dataclass(frozen=True)
class CameraSlot:
    """One camera's rectangle in token cells of the packed first-frame grid."""

    camera: str
    top: int
    left: int
    rows: int
    cols: int


def pack_layout(cameras: Sequence[str], grid_rows: int, grid_cols: int, head_rows: int | None = None) -> list[CameraSlot]:
    """Motus's packing: camera 0 (head) over the top ``head_rows`` rows, up to two more (wrists) side by
    side in the rows below (left half, right half). A missing wrist leaves its half black."""
    if not 1 <= len(cameras) <= 3:
        raise ValueError(f"Motus packs one head camera and up to two wrist cameras; got {len(cameras)}: "
                         f"{list(cameras)} (choose with --set policy.cameras=[...])")
    head_rows = grid_rows * 2 // 3 if head_rows is None else head_rows
    if len(cameras) == 1:
        return [CameraSlot(cameras[0], 0, 0, grid_rows, grid_cols)]
    if not 0 < head_rows < grid_rows:
        raise ValueError(f"policy.head_rows must be between 1 and {grid_rows - 1}, got {head_rows}")
    half = grid_cols // 2
    slots = [CameraSlot(cameras[0], 0, 0, head_rows, grid_cols),
             CameraSlot(cameras[1], head_rows, 0, grid_rows - head_rows, half)]
    if len(cameras) == 3:
        slots.append(CameraSlot(cameras[2], head_rows, half, grid_rows - head_rows, grid_cols - half))
    return slots


def fit_into(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Resize ``[N, 3, h, w]`` keeping aspect, pad black, centred (Motus's ``resize_with_padding``)."""
    h, w = image.shape[-2:]
    fit = ImageFit(height, width, resize="keep_aspect", pad="centre")
    out_h, out_w, top, left, ch, cw = fit.fitted_box(h, w)
    resized = F.interpolate(image, size=(ch, cw), mode="bilinear", align_corners=False, antialias=True)
    canvas = image.new_zeros(image.shape[0], image.shape[1], out_h, out_w)
    canvas[..., top : top + ch, left : left + cw] = resized
    return canvas


def grid_shape(video_height: int, video_width: int) -> tuple[int, int]:
    """Rows and columns of the first latent frame's token grid."""
    if video_height % CELL_PX or video_width % CELL_PX:
        raise ValueError(f"Motus video size {video_height}x{video_width} must be a multiple of {CELL_PX} pixels "
                         "(VAE 16x, 2x2 patches): set policy.video_height / policy.video_width")
    return video_height // CELL_PX, video_width // CELL_PX


def pack_frames(slots: Sequence[CameraSlot], cols: int, rows: int, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Cameras ``[B, T, 3, h, w]`` -> packed frames ``[B, T, 3, H, W]`` (black where no camera is)."""
    first = images[slots[0].camera]
    b, t = first.shape[:2]
    canvas = first.new_zeros(b, t, 3, rows * CELL_PX, cols * CELL_PX, dtype=torch.float32)
    for s in slots:
        img = images[s.camera]
        if img.dim() != 5 or img.shape[2] != 3 or img.shape[:2] != (b, t):
            raise ValueError(f"{s.camera} must be [B={b}, T={t}, 3, H, W], got {tuple(img.shape)}")
        fitted = fit_into(img.reshape(b * t, *img.shape[2:]).float(), s.rows * CELL_PX, s.cols * CELL_PX)
        y, x = s.top * CELL_PX, s.left * CELL_PX
        canvas[:, :, :, y : y + fitted.shape[-2], x : x + fitted.shape[-1]] = fitted.view(b, t, *fitted.shape[1:])
    return canvas


@dataclass
class MotusSettings:
    """What the adapter keeps per policy (saved next to the weights, so a reload preprocesses the same way)."""

    camera_keys: list[str]
    head_rows: int | None = None
    query_rows: str = "actions"
    normalization: str = "mean_std"
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    action_mean: list[float] = field(default_factory=list)
    action_std: list[float] = field(default_factory=list)
    state_min: list[float] = field(default_factory=list)
    state_max: list[float] = field(default_factory=list)
    action_min: list[float] = field(default_factory=list)
    action_max: list[float] = field(default_factory=list)
    max_text_len: int = 64


def _stat(stats: Mapping[str, Any] | None, key: str, name: str, dim: int, default: float) -> list[float]:
    st = (stats or {}).get(key) or {}
    if name not in st:
        return [default] * dim
    vals = [float(x) for x in torch.as_tensor(st[name]).reshape(-1).tolist()]
    if len(vals) != dim:
        raise ValueError(f"statistics of {key!r} have {len(vals)} dims, the feature has {dim}")
    return vals


def settings_for(dataset_meta: Any, options: Mapping[str, Any]) -> tuple[MotusSettings, tuple[int, int]]:
    """Cameras, query rows and normalisation for a dataset; also its (state, action) dimensions."""
    feats = dict(getattr(dataset_meta, "features", {}) or {})
    cams = list(options.get("cameras") or [k for k in feats if k.startswith(IMAGE_PREFIX)])
    missing = [c for c in cams if c not in feats]
    if missing:
        raise ValueError(f"cameras {missing} are not dataset features (the dataset has {sorted(feats)})")
    for key in ("observation.state", "action"):
        if key not in feats:
            raise ValueError(f"the dataset has no {key!r} feature; Motus needs state and action")
    sd = int(math.prod(feats["observation.state"]["shape"]))
    ad = int(math.prod(feats["action"]["shape"]))
    stats = getattr(dataset_meta, "stats", None)
    s = MotusSettings(
        camera_keys=cams, head_rows=options.get("head_rows"), query_rows=str(options.get("query_rows", "actions")),
        normalization=str(options.get("normalization", "mean_std")),
        state_mean=_stat(stats, "observation.state", "mean", sd, 0.0),
        state_std=_stat(stats, "observation.state", "std", sd, 1.0),
        action_mean=_stat(stats, "action", "mean", ad, 0.0), action_std=_stat(stats, "action", "std", ad, 1.0),
        state_min=_stat(stats, "observation.state", "min", sd, -1.0),
        state_max=_stat(stats, "observation.state", "max", sd, 1.0),
        action_min=_stat(stats, "action", "min", ad, -1.0), action_max=_stat(stats, "action", "max", ad, 1.0),
    )
    if s.query_rows not in ("actions", "segment"):
        raise ValueError(f"policy.query_rows must be 'actions' or 'segment', got {s.query_rows!r}")
    if s.normalization not in NORMALIZATIONS:
        raise ValueError(f"policy.normalization must be one of {NORMALIZATIONS}, got {s.normalization!r}")
    return s, (sd, ad)


def normalize(x: torch.Tensor, settings: MotusSettings, which: str) -> torch.Tensor:
    """State/action normalisation: z-score (afp's default), min-max to [-1, 1] (Motus's own) or none."""
    if settings.normalization == "none":
        return x
    dev = x.device
    if settings.normalization == "min_max":
        lo = torch.tensor(getattr(settings, f"{which}_min"), device=dev)
        hi = torch.tensor(getattr(settings, f"{which}_max"), device=dev)
        return (x - lo) / (hi - lo).clamp(min=1e-6) * 2 - 1
    m = torch.tensor(getattr(settings, f"{which}_mean"), device=dev)
    s = torch.tensor(getattr(settings, f"{which}_std"), device=dev)
    return (x - m) / s.clamp(min=1e-6)


def task_strings(batch: Mapping[str, Any]) -> list[str]:
    """The batch's task strings (the trainer collates LeRobot's ``task`` into a list)."""
    task = batch["task"]
    return [task] if isinstance(task, str) else [str(t) for t in task]
