"""The ``fastwam`` adapter: LeRobot 0.6.1's FastWAM (Wan2.2 video expert + action expert in a MoT layout).

FastWAM runs, in every layer, one joint attention over ``[video tokens | action tokens]`` through
``MoTLayer._mixed_attention(q_cat, k_cat, v_cat, attention_mask)`` (SDPA with a boolean MoT mask:
action rows see the first latent frame and all action tokens). SDPA returns no weights, so during
capture each layer's ``_mixed_attention`` is shadowed by an *instance* attribute that records the action
rows from the same q and k (already rotated) and mask, then calls the original
(:mod:`afp_adapters.fastwam.capture`); leaving the context deletes the attribute.

Token layout (read in ``FastWAM._run_training_mot``): the video tokens of latent frame 0 (the clean
current frame) come first, in raster order over ``(H / 16 / 2) x (W / 16 / 2)`` cells (Wan2.2 VAE 16x,
then the DiT's 2 x 2 patches). Cameras are resized to ``image_size[0] x image_size[1] / n_cameras`` and
concatenated along the width in sorted key order, so each camera is a sub-rectangle of that grid
(``ViewGrid.row_stride`` = the full width). a-bar averages over heads, every action token and every MoT
layer (all layers are trainable; with ``freeze_video_expert`` the action blocks still are).

``build_policy`` with ``{"tiny": true}`` builds a small FastWAM offline (see
:mod:`afp_adapters.fastwam.tiny`); otherwise it is LeRobot's own constructor, which downloads the
Wan2.2 VAE and UMT5 text encoder (the path users take; fine-tuning usually starts from ``load_policy``).
``describe(policy)`` says which one is running (``tiny``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ContextManager, Mapping

import torch
from torch import nn

from afp.kit import (
    AdapterBase,
    AdapterInfo,
    AttentionRecord,
    ImageFit,
    PolicyStates,
    TokenGrid,
    ViewGrid,
    recording,
    require_package,
    unwrap_policy,
)
from afp.kit.lerobot import is_mask_key, make_config
from afp_adapters.fastwam.capture import mixed_attention

TINY_MARKER = "afp_fastwam_tiny.json"
VAE_SPATIAL = 16  # Wan2.2 VAE (WanVideoVAE38.upsampling_factor)
VAE_TEMPORAL = 4
LOADER = "lerobot.policies.fastwam.modeling_fastwam:FastWAMPolicy.from_pretrained"


@dataclass
class FastWAMState:
    """The policy's own pre/post processors and whether it is afp's tiny build."""

    preprocessor: Any
    postprocessor: Any
    tiny: bool


class FastWAMAdapter(AdapterBase):
    """PolicyAdapter for LeRobot's FastWAM. Policy overrides are FastWAMConfig fields, plus ``tiny``."""

    name = "fastwam"

    def __init__(self) -> None:
        self.states: PolicyStates[FastWAMState] = PolicyStates("FastWAM processors")

    # -- construction ---------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        require_package("lerobot", "lerobot")
        overrides = dict(overrides or {})
        tiny = bool(overrides.pop("tiny", False))
        if tiny:
            from afp_adapters.fastwam.tiny import tiny_policy_class, tiny_policy_overrides

            action_dim, proprio_dim = self._dims(dataset_meta)
            overrides = {**tiny_policy_overrides(action_dim, proprio_dim), **overrides}
            cls = tiny_policy_class()
        else:
            from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy as cls
        cfg = make_config("fastwam", dataset_meta, overrides)
        cfg.set_dataset_feature_metadata({k: v for k, v in dataset_meta.features.items() if not is_mask_key(k)})
        policy = cls(config=cfg)
        policy.to(cfg.device)
        self._make_processors(policy, dataset_meta.stats, tiny=tiny)
        return policy

    @staticmethod
    def _dims(dataset_meta: Any) -> tuple[int, int | None]:
        feats = dataset_meta.features
        if "action" not in feats:
            raise ValueError("the dataset has no 'action' feature; FastWAM needs one")
        action_dim = int(feats["action"]["shape"][-1])
        state = feats.get("observation.state")
        return action_dim, (int(state["shape"][-1]) if state is not None else None)

    def _make_processors(self, policy: nn.Module, stats: Any, pretrained_path: str | None = None, *,
                         tiny: bool) -> None:
        from lerobot.policies.factory import make_pre_post_processors

        if pretrained_path is not None:
            pre, post = make_pre_post_processors(policy.config, pretrained_path=pretrained_path)
        else:
            pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
        self.states.set(policy, FastWAMState(pre, post, tiny))

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """A folder written by :meth:`save_policy` (tiny or real) or a LeRobot FastWAM checkpoint.

        ``kwargs`` are the run's policy options; ``tiny`` is read from the folder, not from them.
        """
        require_package("lerobot", "lerobot")
        kwargs = {k: v for k, v in kwargs.items() if k != "tiny"}
        p = Path(path)
        tiny = (p / TINY_MARKER).is_file()
        if tiny:
            from lerobot.configs.policies import PreTrainedConfig

            from afp_adapters.fastwam.tiny import load_frozen_parts, tiny_policy_class

            cls = tiny_policy_class()  # imports lerobot's fastwam modules, which register its config type
            cfg = PreTrainedConfig.from_pretrained(str(p))
            policy = cls.from_pretrained(str(p), config=cfg)
            load_frozen_parts(policy, p)
        else:
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

            cfg = PreTrainedConfig.from_pretrained(path)
            for k, v in kwargs.items():
                if not hasattr(cfg, k):
                    raise ValueError(f"unknown FastWAM policy option {k!r} (not a FastWAMConfig field)")
                setattr(cfg, k, v)
            if dataset_meta is not None:
                cfg.set_dataset_feature_metadata({k: v for k, v in dataset_meta.features.items() if not is_mask_key(k)})
            policy = FastWAMPolicy.from_pretrained(path, config=cfg)
        try:
            self._make_processors(policy, None, pretrained_path=str(p), tiny=tiny)
        except (FileNotFoundError, OSError, ValueError):
            self._make_processors(policy, getattr(dataset_meta, "stats", None), tiny=tiny)
        return policy

    # -- structure ------------------------------------------------------------------------------
    def camera_keys(self, policy: nn.Module) -> list[str]:
        # FastWAM concatenates cameras in sorted key order (modeling_fastwam._stack_video_from_images).
        return sorted(policy.config.image_features)

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        from lerobot.datasets.factory import resolve_delta_timestamps

        delta = resolve_delta_timestamps(policy.config, dataset_meta) or {}
        return {k: v for k, v in delta.items() if not is_mask_key(k)} or None

    def _layout(self, policy: nn.Module) -> dict[str, int]:
        cfg = policy.config
        video = cfg.video_dit_config
        ph, pw = int(video["patch_size"][1]), int(video["patch_size"][2])
        height, width = (int(x) for x in cfg.image_size)
        cams = self.camera_keys(policy)
        per_cam_w = width // len(cams)
        cell_h, cell_w = VAE_SPATIAL * ph, VAE_SPATIAL * pw
        if height % cell_h or per_cam_w % cell_w:
            raise ValueError(
                f"FastWAM image_size {cfg.image_size} with {len(cams)} cameras does not split into whole "
                f"{cell_h}x{cell_w}-pixel tokens per camera (each camera must be a multiple of {cell_w} wide)"
            )
        rows, cols_per_cam = height // cell_h, per_cam_w // cell_w
        frames = cfg.model_video_frames
        latent_frames = 1 + (frames - 1) // VAE_TEMPORAL
        per_frame = rows * cols_per_cam * len(cams)
        return {"rows": rows, "cols_per_cam": cols_per_cam, "stride": cols_per_cam * len(cams),
                "video_len": latent_frames * per_frame, "action_len": int(cfg.action_horizon),
                "cam_h": height, "cam_w": per_cam_w}

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any] | None = None) -> TokenGrid:
        lay = self._layout(policy)
        fit = ImageFit(lay["cam_h"], lay["cam_w"], resize="stretch")
        views = [ViewGrid(cam, i * lay["cols_per_cam"], lay["rows"], lay["cols_per_cam"], fit, row_stride=lay["stride"])
                 for i, cam in enumerate(self.camera_keys(policy))]
        return TokenGrid(tuple(views))

    def query_rows(self, policy: nn.Module) -> torch.Tensor:
        """Positions of the action tokens in the joint sequence (they follow all video tokens)."""
        lay = self._layout(policy)
        return torch.arange(lay["video_len"], lay["video_len"] + lay["action_len"])

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        pre = self.states.get(policy).preprocessor
        return pre({k: v for k, v in batch.items() if not is_mask_key(k)})

    def trained_layers(self, policy: nn.Module) -> list[int]:
        return [i for i, layer in enumerate(policy.model.mot.layers) if any(p.requires_grad for p in layer.parameters())]

    # -- capture --------------------------------------------------------------------------------
    def attention_capture(self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
                          ) -> ContextManager[AttentionRecord]:
        """Shadow each trained layer's ``_mixed_attention`` with a recording wrapper; removed on exit."""
        policy = unwrap_policy(policy)
        layers = policy.model.mot.layers
        installed = [(i, layers[i]) for i in self.trained_layers(policy)]
        return recording(self.token_grid(policy), reference, mixed_attention(installed, self.query_rows(policy)))

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """LeRobot's native layout (config, ``model.safetensors``, processors); tiny builds add their frozen parts."""
        policy = unwrap_policy(policy)
        state = self.states.get(policy)
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        policy.save_pretrained(out)
        state.preprocessor.save_pretrained(out)
        state.postprocessor.save_pretrained(out)
        if state.tiny:
            from afp_adapters.fastwam.tiny import save_frozen_parts

            save_frozen_parts(policy, out)
            (out / TINY_MARKER).write_text(json.dumps({"tiny": True, "note": "VAE/text encoder are random tiny ones"}))

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        info: dict[str, Any] = {}
        tiny = False
        if policy is not None:
            policy = unwrap_policy(policy)
            grid = self.token_grid(policy)
            tiny = self.states.get(policy).tiny
            info = {
                "tiny": tiny,
                "trained_layers": self.trained_layers(policy),
                "cameras": self.camera_keys(policy),
                "tokens_per_camera": {v.camera: f"{v.rows}x{v.cols}" for v in grid.views},
                "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
                "extra": {"token_grid": grid.to_dict()},
            }
        return AdapterInfo(
            name=self.name,
            policy_class="lerobot.policies.fastwam.modeling_fastwam.FastWAMPolicy",
            attention="MoTLayer._mixed_attention (joint [video | action] SDPA with the MoT mask): probe from its "
                      "q/k through an instance-level wrapper",
            query_rows="all action tokens of the joint [video | action] sequence",
            layers="every MoT layer with trainable parameters (mean over layers, heads and action tokens)",
            image_fit="cameras in sorted key order, each stretched to image_size[0] x image_size[1]/n_cameras and "
                      "concatenated along the width; tokens of the first latent frame (32 px per token)",
            checkpoint_format="lerobot",
            # A tiny build's VAE/text encoder are afp's random tiny ones: only afp can rebuild them.
            loader="afp_adapters.fastwam.adapter:load_saved" if tiny else LOADER,
            loader_needs_afp=tiny,
            **info,
        )


def load_saved(path: str) -> nn.Module:
    """Load a folder written by :meth:`FastWAMAdapter.save_policy` (the tiny build's ``AdapterInfo.loader``)."""
    return FastWAMAdapter().load_policy(path)
