"""What the SmolVLA and pi0.5 adapters share: LeRobot build/load/processors/save and the forward wrapper.

Each subclass says how to find its token grid and how to capture its attention; everything the user
keeps (the policy's own config, processors, normalisation, tokenisation and native save format) goes
through :class:`afp.kit.lerobot.LeRobotPolicyIO`.
"""

from __future__ import annotations

import contextlib
from typing import Any, ContextManager, Mapping

import torch
from torch import nn

from afp.kit.probe import LayerProbes
from afp.kit.lerobot import LeRobotPolicyIO, is_mask_key
from afp.protocol import AdapterOutput, TokenGrid, check_attention

EMPTY_CAMERA_MARK = ".empty_camera_"


class LeRobotVLAAdapter:
    """Base class; subclasses set ``name``/``policy_type`` and implement the grid and capture hooks."""

    name: str = ""
    policy_type: str = ""

    def __init__(self, layers: list[int] | None = None) -> None:
        """``layers``: restrict a-bar to these layer indices (default: every layer that is trained)."""
        self.io = LeRobotPolicyIO(self.policy_type)
        self.layers = None if layers is None else [int(i) for i in layers]

    # -- hooks for subclasses ---------------------------------------------------------------------------
    def _build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any]]:
        """Turn afp-only options (``tiny``) into config overrides and a construction context."""
        return overrides, contextlib.nullcontext()

    def _load_context(self, path: str) -> ContextManager[Any]:
        return contextlib.nullcontext()

    def _after_build(self, policy: nn.Module, overrides: Mapping[str, Any]) -> None:
        pass

    def _capture(self, policy: nn.Module, grid: TokenGrid, batch: Mapping[str, Any]) -> ContextManager[LayerProbes]:
        raise NotImplementedError

    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        raise NotImplementedError

    def counted_layers(self, policy: nn.Module) -> list[int]:
        raise NotImplementedError

    # -- PolicyAdapter ----------------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        overrides = dict(overrides or {})
        cfg_overrides, ctx = self._build_context(overrides)
        with ctx:
            policy = self.io.build(dataset_meta, cfg_overrides)
        self._after_build(policy, overrides)
        return policy

    def load_policy(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        with self._load_context(path):
            policy = self.io.load(path, dataset_meta, **kwargs)
        self._after_build(policy, {})
        return policy

    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        """The policy's own ``requires_grad`` flags (set by its ``train_expert_only``/``freeze_*`` options)."""
        return [(n, p) for n, p in policy.named_parameters() if p.requires_grad]

    def camera_keys(self, policy: nn.Module) -> list[str]:
        return [k for k in policy.config.image_features if EMPTY_CAMERA_MARK not in k]

    def present_cameras(self, policy: nn.Module, batch: Mapping[str, Any]) -> list[str]:
        """Cameras in the order the policy embeds them (config order, those present in the batch)."""
        keys = [k for k in self.camera_keys(policy) if k in batch]
        if not keys:
            raise ValueError(
                f"the batch has none of the policy's cameras {self.camera_keys(policy)} (batch keys: {sorted(batch)})"
            )
        return keys

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        return self.io.delta_timestamps(policy, dataset_meta)

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        return self.io.preprocess(policy, batch)

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        batch = {k: v for k, v in batch.items() if not is_mask_key(k)}
        grid = self.token_grid(policy, batch)
        if not capture:
            loss, info = policy.forward(batch)
            return AdapterOutput(action_loss=loss, attention=None, grid=grid, info=_plain(info))
        with self._capture(policy, grid, batch) as probes:
            loss, info = policy.forward(batch)
        layer_attention = probes.stacked()
        attention = layer_attention.mean(dim=0)
        check_attention(attention, grid, batch_size=loss_batch(batch))
        out_info = _plain(info)
        out_info["afp_layers"] = float(len(probes))
        return AdapterOutput(action_loss=loss, attention=attention, grid=grid, layer_attention=layer_attention,
                             info=out_info)

    def save_policy(self, policy: nn.Module, path: str) -> None:
        self.io.save(policy, path)


def loss_batch(batch: Mapping[str, Any]) -> int | None:
    a = batch.get("action")
    return int(a.shape[0]) if isinstance(a, torch.Tensor) else None


def _plain(info: Mapping[str, Any]) -> dict[str, float]:
    out = {}
    for k, v in info.items():
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[k] = float(v)
    return out
