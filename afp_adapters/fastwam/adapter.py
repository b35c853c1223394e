"""The ``fastwam`` adapter: LeRobot 0.6.1's FastWAM (Wan2.2 video expert + action expert in a MoT layout).

FastWAM runs, in every layer, one joint attention over ``[video tokens | action tokens]`` through
``MoTLayer._mixed_attention(q_cat, k_cat, v_cat, attention_mask)`` (SDPA with a boolean MoT mask:
action rows see the first latent frame and all action tokens). SDPA returns no weights, so during
capture each layer's ``_mixed_attention`` is shadowed by an *instance* attribute that reads the action
rows with :func:`afp.kit.probe.probe_attention` from the same q and k (already rotated) and mask,
then calls the original; leaving the context deletes the attribute, so the class is never patched.

Token layout (read in ``FastWAM._run_training_mot``): the video tokens of latent frame 0 (the clean
current frame) come first, in raster order over ``(H / 16 / 2) x (W / 16 / 2)`` cells (Wan2.2 VAE 16x,
then the DiT's 2 x 2 patches). Cameras are resized to ``image_size[0] x image_size[1] / n_cameras`` and
concatenated along the width in sorted key order, so each camera is a sub-rectangle of that grid
(``ViewGrid.row_stride`` = the full width). a-bar averages over heads, every action token and every MoT
layer (all layers are trainable; with ``freeze_video_expert`` the action blocks still are).

``build_policy`` with ``{"tiny": true}`` builds a small FastWAM offline (see
:mod:`afp_adapters.fastwam.tiny`); otherwise it is LeRobot's own constructor, which downloads the
Wan2.2 VAE and UMT5 text encoder (the path users take; fine-tuning usually starts from ``load_policy``).
"""

from __future__ import annotations

import json
import weakref
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch
from torch import nn

from afp.kit.probe import LayerProbes, check_capture_has_grad, outside_checkpoint, probe_attention
from afp.extras import require_package
from afp.kit.lerobot import is_mask_key, make_config
from afp.protocol import AdapterOutput, ImageFit, TokenGrid, ViewGrid, check_attention

TINY_MARKER = "afp_fastwam_tiny.json"
VAE_SPATIAL = 16  # Wan2.2 VAE (WanVideoVAE38.upsampling_factor)
VAE_TEMPORAL = 4


class FastWAMAdapter:
    """PolicyAdapter for LeRobot's FastWAM. Policy overrides are FastWAMConfig fields, plus ``tiny``."""

    name = "fastwam"

    def __init__(self) -> None:
        self._processors: "weakref.WeakKeyDictionary[nn.Module, tuple[Any, Any]]" = weakref.WeakKeyDictionary()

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
        self._make_processors(policy, dataset_meta.stats)
        if tiny:
            object.__setattr__(policy, "_afp_tiny", True)
        return policy

    @staticmethod
    def _dims(dataset_meta: Any) -> tuple[int, int | None]:
        feats = dataset_meta.features
        if "action" not in feats:
            raise ValueError("the dataset has no 'action' feature; FastWAM needs one")
        action_dim = int(feats["action"]["shape"][-1])
        state = feats.get("observation.state")
        return action_dim, (int(state["shape"][-1]) if state is not None else None)

    def _make_processors(self, policy: nn.Module, stats: Any, pretrained_path: str | None = None) -> None:
        from lerobot.policies.factory import make_pre_post_processors

        if pretrained_path is not None:
            pre, post = make_pre_post_processors(policy.config, pretrained_path=pretrained_path)
        else:
            pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
        self._processors[policy] = (pre, post)

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """A folder written by :meth:`save_policy` (tiny or real) or a LeRobot FastWAM checkpoint."""
        require_package("lerobot", "lerobot")
        p = Path(path)
        if (p / TINY_MARKER).is_file():
            from lerobot.configs.policies import PreTrainedConfig

            from afp_adapters.fastwam.tiny import load_frozen_parts, tiny_policy_class

            cfg = PreTrainedConfig.from_pretrained(str(p))
            policy = tiny_policy_class().from_pretrained(str(p), config=cfg)
            load_frozen_parts(policy, p)
            object.__setattr__(policy, "_afp_tiny", True)
        else:
            from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy
            from lerobot.configs.policies import PreTrainedConfig

            cfg = PreTrainedConfig.from_pretrained(path)
            if dataset_meta is not None:
                cfg.set_dataset_feature_metadata({k: v for k, v in dataset_meta.features.items() if not is_mask_key(k)})
            policy = FastWAMPolicy.from_pretrained(path, config=cfg, **kwargs)
        try:
            self._make_processors(policy, None, pretrained_path=str(p))
        except (FileNotFoundError, OSError, ValueError):
            self._make_processors(policy, getattr(dataset_meta, "stats", None))
        return policy

    def _procs(self, policy: nn.Module) -> tuple[Any, Any]:
        try:
            return self._processors[policy]
        except KeyError as e:
            raise RuntimeError("this FastWAM policy was not built or loaded by the fastwam adapter") from e

    # -- protocol -------------------------------------------------------------------------------
    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in policy.named_parameters() if p.requires_grad]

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
        pre, _ = self._procs(policy)
        return pre({k: v for k, v in batch.items() if not is_mask_key(k)})

    def probed_layers(self, policy: nn.Module) -> list[int]:
        return [i for i, layer in enumerate(policy.model.mot.layers) if any(p.requires_grad for p in layer.parameters())]

    @contextmanager
    def capture(self, policy: nn.Module) -> Iterator[LayerProbes]:
        """Shadow each probed layer's ``_mixed_attention`` with a recording wrapper; restored on exit."""
        layers = policy.model.mot.layers
        rows = self.query_rows(policy)
        cols = self.token_grid(policy).key_indices()
        total = int(rows[-1]) + 1
        record = LayerProbes()
        installed: list[tuple[nn.Module, Any]] = []
        try:
            for idx in self.probed_layers(policy):
                layer = layers[idx]
                previous = layer.__dict__.get("_mixed_attention")
                inner = layer._mixed_attention
                layer.__dict__["_mixed_attention"] = _recording_mixed_attention(inner, layer, idx, record, rows, cols, total)
                installed.append((layer, previous))
            yield record
        finally:
            for layer, previous in installed:
                if previous is None:
                    layer.__dict__.pop("_mixed_attention", None)
                else:
                    layer.__dict__["_mixed_attention"] = previous

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        grid = self.token_grid(policy)
        if capture:
            with self.capture(policy) as rec:
                loss, metrics = policy.forward(dict(batch))
            layer_att = rec.stacked()
            attention = layer_att.mean(dim=0)
            check_capture_has_grad(attention, "fastwam")
            check_attention(attention, grid)
        else:
            loss, metrics = policy.forward(dict(batch))
            layer_att = attention = None
        info = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        return AdapterOutput(loss, attention, grid, layer_att, info)

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """LeRobot's native layout (config, ``model.safetensors``, processors); tiny builds add their frozen parts."""
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        policy.save_pretrained(out)
        pre, post = self._procs(policy)
        pre.save_pretrained(out)
        post.save_pretrained(out)
        if getattr(policy, "_afp_tiny", False):
            from afp_adapters.fastwam.tiny import save_frozen_parts

            save_frozen_parts(policy, out)
            (out / TINY_MARKER).write_text(json.dumps({"tiny": True, "note": "VAE/text encoder are random tiny ones"}))

    def describe(self, policy: nn.Module | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "attention": "probe at MoTLayer._mixed_attention (instance-level wrapper, SDPA untouched)",
            "query_rows": "all action tokens of the joint [video | action] sequence",
            "image_tokens": "first latent frame, cameras side by side (ViewGrid.row_stride)",
        }
        if policy is not None:
            d["token_grid"] = self.token_grid(policy).to_dict()
            d["probed_layers"] = self.probed_layers(policy)
        return d


def _recording_mixed_attention(inner: Callable[..., torch.Tensor], layer: nn.Module, idx: int, record: LayerProbes,
                               rows: torch.Tensor, cols: torch.Tensor, total: int) -> Callable[..., torch.Tensor]:
    heads = int(layer.num_heads)

    def wrapper(q_cat: torch.Tensor, k_cat: torch.Tensor, v_cat: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        if q_cat.shape[1] == total:  # the joint [video | action] call (not the cached-inference paths)
            b, s, _ = q_cat.shape
            q = q_cat.view(b, s, heads, -1).transpose(1, 2)
            k = k_cat.view(b, k_cat.shape[1], heads, -1).transpose(1, 2)
            mask = attention_mask.to(device=q.device)
            with outside_checkpoint():
                res = probe_attention(q, k, rows.to(q.device), cols.to(q.device), mask=mask)
            record.add(res.attention, idx)
        return inner(q_cat=q_cat, k_cat=k_cat, v_cat=v_cat, attention_mask=attention_mask)

    return wrapper
