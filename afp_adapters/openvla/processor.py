"""OpenVLA's inputs: the prompt, the action tokenizer, image pixels, and the batch the model trains on.

Following OpenVLA's fine-tuning recipe:

- Prompt ``"In: What action should the robot take to {instruction}?\\nOut: "`` (instruction lower-cased),
  then the action tokens and ``</s>``; the loss is on the action tokens and ``</s>`` only. The ids are built
  directly (prompt ids + action ids + eos), never by round-tripping action tokens through text.
- Actions are normalised to [-1, 1] with the dataset's 1st/99th percentiles (min/max when the dataset has no
  quantiles), discretised into 256 bins and mapped onto the ids just below ``vocab_size`` (the
  embedding rows minus ``pad_to_multiple_of``): ``id = vocab_size - bucket``, as OpenVLA's ``ActionTokenizer``.
- Pixels: resized to the towers' ``image_sizes`` (``resize-naive``: stretch; ``letterbox``: pad to square with
  the mean colour first), normalised with each tower's mean/std from ``preprocessor_config.json``, the towers'
  copies stacked on channels (6 channels for the fused DINOv2 + SigLIP backbone).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from afp.kit import ImageFit, UserError

__all__ = [
    "IGNORE_INDEX",
    "IMAGE_PREFIX",
    "PROMPT_TEMPLATE",
    "ActionTokenizer",
    "OpenVLAProcessor",
    "OpenVLASettings",
    "action_bounds",
    "image_stats",
    "norm_stats_entry",
]

IGNORE_INDEX = -100
PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut: "
IMAGE_PREFIX = "observation.images."
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
#: Llama-2's SentencePiece "empty" token that OpenVLA's prompt ends with at training and inference.
LLAMA2_EMPTY_TOKEN = "\u2581"


@dataclass(frozen=True)
class ActionTokenizer:
    """OpenVLA's action discretisation: 256 bin edges on [-1, 1], ``id = vocab_size - bucket``, bucket in 1..256."""

    vocab_size: int
    n_bins: int = 256
    min_action: float = -1.0
    max_action: float = 1.0

    def __post_init__(self) -> None:
        if self.vocab_size <= self.n_bins:
            raise ValueError(f"vocabulary ({self.vocab_size}) must be larger than the number of bins ({self.n_bins})")

    @property
    def bins(self) -> torch.Tensor:
        return torch.linspace(self.min_action, self.max_action, self.n_bins, dtype=torch.float64)

    @property
    def bin_centers(self) -> torch.Tensor:
        b = self.bins
        return (b[:-1] + b[1:]) / 2

    @property
    def first_id(self) -> int:
        """Smallest id an action can take."""
        return self.vocab_size - self.n_bins

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        a = actions.detach().to(torch.float64).clamp(self.min_action, self.max_action)
        bucket = torch.bucketize(a, self.bins.to(a.device), right=True)  # == np.digitize, in [1, n_bins]
        return (self.vocab_size - bucket).to(torch.long)

    def decode(self, ids: torch.Tensor) -> torch.Tensor:
        idx = (self.vocab_size - ids.to(torch.long) - 1).clamp(0, self.n_bins - 2)
        return self.bin_centers.to(ids.device)[idx].to(torch.float32)


@dataclass
class OpenVLASettings:
    """What the adapter remembers about one policy (saved in ``afp_openvla.json``)."""

    camera_keys: list[str]
    base_path: str | None = None
    chunk_size: int = 1
    action_dim: int = 7
    action_low: list[float] = field(default_factory=list)
    action_high: list[float] = field(default_factory=list)
    lora_r: int = 32
    lora_alpha: int = 16
    lora_dropout: float = 0.0
    image_means: list[list[float]] = field(default_factory=list)
    image_stds: list[list[float]] = field(default_factory=list)
    unnorm_key: str = "afp_dataset"
    merge_lora: bool = False
    tiny: bool = False
    dtype: str = "auto"


def image_stats(fields: Mapping[str, Any], folder: Path | None) -> tuple[list[list[float]], list[list[float]]]:
    """Per-tower mean/std: the checkpoint's ``preprocessor_config.json``, else the towers' published values."""
    if folder is not None:
        proc = folder / "preprocessor_config.json"
        if proc.is_file():
            data = json.loads(proc.read_text())
            if "means" in data and "stds" in data:
                return [list(m) for m in data["means"]], [list(s) for s in data["stds"]]
    out_m, out_s = [], []
    for mid in fields.get("timm_model_ids", []):
        siglip = "siglip" in str(mid).lower()
        out_m.append(list(SIGLIP_MEAN if siglip else IMAGENET_MEAN))
        out_s.append(list(SIGLIP_STD if siglip else IMAGENET_STD))
    return out_m, out_s


def action_bounds(stats: Mapping[str, Any] | None, action_dim: int) -> tuple[list[float], list[float]]:
    """OpenVLA normalises actions with the 1st/99th percentiles; fall back to min/max, then to [-1, 1]."""
    st = (stats or {}).get("action") or {}

    def pick(*names: str) -> list[float] | None:
        for n in names:
            if n in st:
                return [float(x) for x in torch.as_tensor(st[n]).reshape(-1).tolist()]
        return None

    lo, hi = pick("q01", "min"), pick("q99", "max")
    if lo is None or hi is None:
        return [-1.0] * action_dim, [1.0] * action_dim
    if len(lo) != action_dim or len(hi) != action_dim:
        raise UserError(f"action statistics have {len(lo)} dims but the dataset's action has {action_dim}")
    return lo, hi


def norm_stats_entry(settings: OpenVLASettings, stats: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``norm_stats[unnorm_key]`` as OpenVLA's ``predict_action`` reads it: q01/q99 (the bounds training
    used) and mask (every dimension normalised), plus the dataset's other statistics where it has them."""
    action: dict[str, Any] = {"q01": list(settings.action_low), "q99": list(settings.action_high),
                              "mask": [True] * settings.action_dim}
    st = (stats or {}).get("action") or {}
    for k in ("mean", "std", "min", "max"):
        if k in st:
            action[k] = [float(x) for x in torch.as_tensor(st[k]).reshape(-1).tolist()]
    return {"action": action}


def fit_of(fields: Mapping[str, Any]) -> ImageFit:
    """How camera images become the towers' square input (``image_resize_strategy``)."""
    size = int((fields.get("image_sizes") or [224])[0])
    strategy = str(fields.get("image_resize_strategy", "resize-naive"))
    if strategy == "letterbox":
        return ImageFit(size, size, resize="keep_aspect", pad="centre")
    if strategy in ("resize-naive", "resize-crop"):
        return ImageFit(size, size, resize="stretch")
    raise UserError(f"unknown OpenVLA image_resize_strategy {strategy!r} (resize-naive, resize-crop, letterbox)")


class OpenVLAProcessor:
    """Turns a raw afp batch (images, ``action``, ``task``) into the model's inputs for one policy."""

    def __init__(self, tokenizer: Any, settings: OpenVLASettings, fields: Mapping[str, Any], vocab_size: int) -> None:
        self.tokenizer = tokenizer
        self.settings = settings
        self.fields = dict(fields)
        self.actions = ActionTokenizer(vocab_size=int(vocab_size), n_bins=int(fields.get("n_action_bins", 256)))
        self.fit = fit_of(fields)

    # -- text --------------------------------------------------------------------------------------------
    def prompt_ids(self, instruction: str) -> list[int]:
        """BOS + the OpenVLA prompt, ending where the first action token goes."""
        tok = self.tokenizer
        text = PROMPT_TEMPLATE.format(instruction=instruction.strip().lower())
        ids = list(tok(text, add_special_tokens=True).input_ids)
        if tok.bos_token_id is not None and (not ids or ids[0] != tok.bos_token_id):
            ids = [tok.bos_token_id, *ids]
        # Llama's SentencePiece swallows the trailing space; OpenVLA's predict_action re-appends "▁" (29871).
        if LLAMA2_EMPTY_TOKEN in tok.get_vocab():
            space = int(tok.convert_tokens_to_ids(LLAMA2_EMPTY_TOKEN))
            if ids[-1] != space:
                ids.append(space)
        return ids

    # -- actions -----------------------------------------------------------------------------------------
    def normalise_actions(self, action: torch.Tensor) -> torch.Tensor:
        lo = torch.tensor(self.settings.action_low, dtype=torch.float32, device=action.device)
        hi = torch.tensor(self.settings.action_high, dtype=torch.float32, device=action.device)
        span = (hi - lo).clamp(min=1e-8)
        return (2 * (action.float() - lo) / span - 1).clamp(-1, 1)

    # -- images ------------------------------------------------------------------------------------------
    def pixel_values(self, image: torch.Tensor, cam: str) -> torch.Tensor:
        """``[B, 3, H, W]`` in [0, 1] (or uint8) -> ``[B, 3 * n_towers, S, S]`` normalised per tower."""
        s = self.settings
        if image.dim() == 5:  # [B, T, C, H, W] from delta timestamps: the current frame is the last one
            image = image[:, -1]
        if image.dim() != 4 or image.shape[1] != 3:
            raise UserError(f"{cam} must be [B, 3, H, W] floats in [0, 1], got shape {tuple(image.shape)}")
        if not image.is_floating_point():
            image = image.float() / 255.0
        size = self.fit.target_height
        if self.fit.resize == "keep_aspect":
            h, w = image.shape[-2:]
            side = max(h, w)
            fill = torch.tensor(s.image_means[0], dtype=image.dtype, device=image.device).view(1, 3, 1, 1)
            canvas = fill.expand(image.shape[0], 3, side, side).clone()
            top, left = (side - h) // 2, (side - w) // 2
            canvas[..., top : top + h, left : left + w] = image
            image = canvas
        image = F.interpolate(image.float(), size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        chans = []
        for mean, std in zip(s.image_means, s.image_stds):
            m = torch.tensor(mean, device=image.device).view(1, 3, 1, 1)
            sd = torch.tensor(std, device=image.device).view(1, 3, 1, 1)
            chans.append((image - m) / sd)
        return torch.cat(chans, dim=1)

    # -- the batch ---------------------------------------------------------------------------------------
    def __call__(self, batch: Mapping[str, Any], *, device: torch.device, dtype: torch.dtype) -> dict[str, Any]:
        s, tok = self.settings, self.tokenizer
        for key in (*s.camera_keys, "action", "task"):
            if key not in batch:
                raise KeyError(f"batch has no {key!r}; expected keys {s.camera_keys + ['action', 'task']}")
        tasks = batch["task"]
        if isinstance(tasks, str):
            tasks = [tasks]
        action = torch.as_tensor(batch["action"])
        if action.dim() == 2:
            action = action.unsqueeze(1)
        if action.dim() != 3 or action.shape[-1] != s.action_dim:
            raise UserError(f"action must be [B, {s.action_dim}] or [B, T, {s.action_dim}], got {tuple(action.shape)}")
        action = action[:, : s.chunk_size]
        b = action.shape[0]
        if len(tasks) != b:
            raise UserError(f"{len(tasks)} task strings for a batch of {b}")
        act_ids = self.actions.encode(self.normalise_actions(action)).reshape(b, -1)
        eos = tok.eos_token_id
        pad = tok.pad_token_id if tok.pad_token_id is not None else eos
        seqs, starts = [], []
        for i, task in enumerate(tasks):
            p = self.prompt_ids(str(task))
            starts.append(len(p))
            seqs.append(p + act_ids[i].tolist() + [eos])
        length = max(len(q) for q in seqs)
        input_ids = torch.full((b, length), pad, dtype=torch.long)
        attention_mask = torch.zeros((b, length), dtype=torch.long)
        labels = torch.full((b, length), IGNORE_INDEX, dtype=torch.long)
        n_act = act_ids.shape[1]
        for i, q in enumerate(seqs):
            input_ids[i, : len(q)] = torch.tensor(q)
            attention_mask[i, : len(q)] = 1
            labels[i, starts[i] : starts[i] + n_act + 1] = input_ids[i, starts[i] : starts[i] + n_act + 1]
        action_pos = torch.tensor(starts).unsqueeze(1) + torch.arange(n_act).unsqueeze(0)  # text positions
        pixels = [self.pixel_values(torch.as_tensor(batch[c]).to(device), c).to(dtype) for c in s.camera_keys]
        return {
            "input_ids": input_ids.to(device),
            "attention_mask": attention_mask.to(device),
            "labels": labels.to(device),
            "pixel_values": pixels,
            "action_positions": action_pos.to(device),
            "action_target": action.reshape(b, -1).to(device),
        }


def feature_shape(feat: Any) -> tuple[int, ...]:
    shape = feat.get("shape") if isinstance(feat, Mapping) else getattr(feat, "shape", None)
    return tuple(int(x) for x in (shape or ()))


def action_dim_of(features: Mapping[str, Any]) -> int:
    if "action" not in features:
        raise UserError("the dataset has no 'action' feature; OpenVLA predicts one")
    d = int(math.prod(feature_shape(features["action"])) or 0)
    if d <= 0:
        raise UserError(f"cannot read the action dimension from the dataset feature {features['action']!r}")
    return d
