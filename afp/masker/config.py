"""Pydantic configs for the mask predictor: the model's sizes and the training run.

The ``reference`` preset matches the paper's reference masker (VMFormer sizes: width 256, FFN 1024,
8 heads, 4 sampling points, one encoder and one decoder layer, one query, T = 5). ``small`` is a
narrow build of the *same* architecture (MobileNetV3 at width 0.5, width 64) for CPU tests and demos.
``cpu`` keeps the full-width (ImageNet-loadable) backbone with width 128 and a narrow fine mask head,
for real use on machines without a GPU (see ``benchmarks/masker_speed.py`` for what each costs).

Configs load from YAML and take ``key=value`` overrides with dotted keys (``model.d_model=128``), so a
run is described by one file plus a few command-line changes; validation errors name each bad field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from afp.config import ConfigError, deep_merge, format_validation_error, parse_set, read_yaml_mapping

TextEncoderName = Literal["minilm", "clip", "hashing"]
SourceKind = Literal["auto", "paper", "lerobot"]


class MaskerConfig(BaseModel):
    """Sizes and options of the mask predictor. Everything that changes parameter shapes lives here."""

    model_config = ConfigDict(extra="forbid")

    d_model: int = Field(256, ge=8, description="shared width of encoder levels, queries and mask features")
    ffn_dim: int = Field(1024, ge=8)
    n_heads: int = Field(8, ge=1)
    n_points: int = Field(4, ge=1, description="deformable sampling points per head and level")
    enc_layers: int = Field(1, ge=0)
    dec_layers: int = Field(1, ge=1)
    num_queries: int = Field(1, ge=1, description="learned region queries; query 0 is the primary saliency query")
    num_frames: int = Field(5, ge=1, description="T: frames per window seen together by the temporal modules")
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    gn_groups: int = Field(32, ge=1, description="GroupNorm groups of the level projections and FPN convs")
    backbone_width: float = Field(1.0, gt=0.0, description="MobileNetV3-Large width multiplier (1.0 has ImageNet weights)")
    backbone_pretrained: bool = Field(True, description="use cached ImageNet weights when present (never downloads)")
    query_temporal: Literal["scalar", "vector", "none"] = Field(
        "scalar", description="query-level temporal summary weights: Linear(C->1) (VMFormer), Linear(C->C), or off"
    )
    head_fine_dim: int | None = Field(
        None, ge=4, description="width of the mask head's s4 output and s2 stage (None: d_model); the CPU-speed knob"
    )
    feature_temporal: bool = Field(True, description="VMFormer's recurrent update on half the channels at each FPN stage")
    text_encoder: TextEncoderName = Field("minilm", description="frozen text encoder; 'hashing' is for fast tests only")
    text_dim: int | None = Field(None, description="embedding width; filled from the encoder when None")
    default_prompt: str = "the robot and the objects it manipulates"

    @model_validator(mode="after")
    def _check(self) -> "MaskerConfig":
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.d_model % self.gn_groups:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by gn_groups ({self.gn_groups})")
        if self.head_fine_dim is not None and (self.head_fine_dim % self.gn_groups or self.head_fine_dim % 2):
            raise ValueError(f"head_fine_dim ({self.head_fine_dim}) must be even and divisible by gn_groups ({self.gn_groups})")
        if self.d_model % 4:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by 4 (sine position embedding, half-channel split)")
        return self


PRESETS: dict[str, dict[str, Any]] = {
    "reference": {},
    "small": {
        "d_model": 64,
        "ffn_dim": 128,
        "n_heads": 4,
        "n_points": 2,
        "gn_groups": 8,
        "backbone_width": 0.5,
        "backbone_pretrained": False,
        "head_fine_dim": 32,
    },
    "cpu": {
        "d_model": 128,
        "ffn_dim": 512,
        "gn_groups": 16,
        "head_fine_dim": 32,
    },
}


def preset(name: str, **overrides: Any) -> MaskerConfig:
    """A model config from a named preset (``reference`` or ``small``) plus field overrides."""
    if name not in PRESETS:
        raise ConfigError(f"unknown masker preset {name!r}; choose one of {sorted(PRESETS)}")
    return MaskerConfig(**{**PRESETS[name], **overrides})


class DataConfig(BaseModel):
    """Where training clips come from and how they are cut."""

    model_config = ConfigDict(extra="forbid")

    root: str | None = Field(None, description="dataset root: paper layout folder or LeRobot v3 dataset")
    source: SourceKind = "auto"
    repo_id: str | None = Field(None, description="LeRobot repo id (only used as a name; data is read from root)")
    mask_store: str | None = Field(None, description="LeRobot only: mask store path (default <root>/afp_masks)")
    cameras: list[str] | None = Field(None, description="LeRobot only: cameras to train on (default: all with masks)")
    val_root: str | None = Field(None, description="separate validation dataset; else hold out episodes")
    val_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="episodes held out per scenario when no val_root")
    short_side: int = Field(224, ge=16, description="frames are resized so their short side is this")
    short_side_min: int | None = Field(None, description="random short side in [min, short_side] for training")
    crop: bool = Field(True, description="random square crops for training batches (frames of different sizes)")
    speed_min: float = Field(0.5, gt=0.0, description="clip speed range: frame step sampled in [min, max]")
    speed_max: float = Field(5.0, gt=0.0)
    reverse_prob: float = Field(0.5, ge=0.0, le=1.0)
    recomposite_prob: float = Field(0.0, ge=0.0, le=1.0, description="paper layout with foreground/: new background")
    clips_per_episode: int = Field(1, ge=1, description="training clips sampled per episode and epoch")


class TrainConfig(BaseModel):
    """One training run of the mask predictor."""

    model_config = ConfigDict(extra="forbid")

    preset: str = "reference"
    model: MaskerConfig = Field(default_factory=MaskerConfig)
    data: DataConfig = Field(default_factory=DataConfig)
    out_dir: str = "runs/masker"
    seed: int = 0
    epochs: int = Field(100, ge=1)
    max_steps: int | None = Field(None, ge=1, description="stop after this many optimiser steps")
    batch_size: int = Field(12, ge=1)
    lr: float = 2e-4
    lr_backbone: float = 2e-5
    lr_offsets_mult: float = Field(0.1, description="reference points and sampling offsets learn at lr * this")
    weight_decay: float = 1e-4
    grad_clip: float = 0.1
    lr_drop_epochs: list[int] = Field(default_factory=lambda: [18, 30])
    lr_drop_factor: float = 0.1
    focal_weight: float = 5.0
    dice_weight: float = 1.0
    temporal_weight: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    val_every: int = Field(1, ge=1, description="validate every N epochs")
    save_every: int = Field(1, ge=1, description="checkpoint every N epochs")
    keep_checkpoints: int = Field(3, ge=1, description="keep this many newest checkpoints of a run (older are deleted)")
    log_every: int = Field(10, ge=1, description="log training loss every N steps")
    bn_recalibration_batches: int = Field(
        16, ge=0, description="before validating and saving, recompute BatchNorm running stats over this many batches"
    )
    device: str = "cpu"
    num_threads: int | None = None
    progress: bool = True

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if isinstance(data, dict):
            name = data.get("preset", "reference")
            if name not in PRESETS:
                raise ValueError(f"unknown masker preset {name!r}; choose one of {sorted(PRESETS)}")
            model = data.get("model") or {}
            if isinstance(model, BaseModel):
                model = model.model_dump(exclude_unset=True)
            data = {**data, "model": {**PRESETS[name], **model}}
        return data


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` overrides to a nested dict (returns a new dict; the same rules as ``afp finetune --set``)."""
    return deep_merge(json.loads(json.dumps(data)), parse_set(overrides))


def load_train_config(path: str | Path | None = None, overrides: list[str] | None = None, **fields: Any) -> TrainConfig:
    """Build a :class:`TrainConfig` from an optional YAML file, keyword fields and ``--set`` overrides."""
    data: dict[str, Any] = read_yaml_mapping(path) if path is not None else {}
    for k, v in fields.items():
        if v is None:
            continue
        if isinstance(v, dict):
            data[k] = {**data.get(k, {}), **v}
        else:
            data[k] = v
    data = apply_overrides(data, overrides or [])
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, "invalid masker training config:")) from e
