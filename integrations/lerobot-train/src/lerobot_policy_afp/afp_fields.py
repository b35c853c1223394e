"""The AFP options both plugin configs add, and the forward that adds the weighted AFP loss.

Everything afp-side goes through public API: the adapter comes from afp's registry by name
(``afp.get_adapter``), attention through the protocol's ``adapter.attention_capture(policy, batch)``, and the
loss through ``afp.pool_mask_to_grid`` / ``afp.afp_loss``. So a policy type here reads a-bar exactly as
``afp finetune`` does with the same adapter.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import torch

from afp.kit.lerobot import MASK_PREFIX, is_mask_key


def drop_mask_features(features: dict[str, Any]) -> None:
    """Mask features are supervision for L_AFP, never policy inputs (and must not be normalised)."""
    for key in [k for k in features if is_mask_key(k)]:
        del features[key]


@dataclass
class AFPOptions:
    """The AFP fields of both configs. Put it before the policy's config in the bases (its
    ``validate_features`` drops the mask features, then defers to the policy's)."""

    afp_lam: float = 0.1  # weight of L_AFP in the returned loss
    afp_reduction: str = "sum"  # "sum" (paper) or "mean" (reference code)
    afp_per_layer: bool = False
    afp_eps: float = 0.01  # samples whose pooled mask sums below eps are left out

    def validate_features(self) -> None:
        drop_mask_features(self.input_features)
        super().validate_features()


@functools.cache
def adapter_named(name: str) -> Any:
    """The afp adapter registered as ``name`` (built once; capture keeps no state between calls)."""
    from afp.kit import get_adapter

    return get_adapter(name)


def afp_forward(policy: Any, adapter_name: str, parent_forward: Any, batch: dict[str, Any], *args: Any,
                **kwargs: Any) -> Any:
    """``parent_forward`` under the adapter's attention capture, plus ``afp_lam * L_AFP`` when training with masks."""
    from afp.kit import afp_loss, pool_mask_to_grid

    masks = {k[len(MASK_PREFIX):]: batch[k] for k in list(batch) if is_mask_key(k)}
    batch = {k: v for k, v in batch.items() if not is_mask_key(k)}
    cfg = policy.config
    if not policy.training or cfg.afp_lam == 0:
        return parent_forward(batch, *args, **kwargs)
    adapter = adapter_named(adapter_name)
    grid = adapter.token_grid(policy, batch)
    missing = [v.camera for v in grid.views if v.camera.split(".")[-1] not in masks]
    if missing:
        raise ValueError(
            f"afp_lam={cfg.afp_lam} needs relevance masks as dataset features "
            f"{[MASK_PREFIX + c.split('.')[-1] for c in missing]}; the batch has none for {missing}"
        )
    masks = {c: (m[:, -1] if m.dim() == 5 else m) for c, m in masks.items()}  # observation history -> current
    with adapter.attention_capture(policy, batch) as rec:
        loss, info = parent_forward(batch, *args, **kwargs)
    attention = rec.layer_attention if cfg.afp_per_layer else rec.attention
    w = pool_mask_to_grid(masks, rec.grid).to(device=attention.device)
    gl = afp_loss(attention, w, reduction=cfg.afp_reduction, per_layer=cfg.afp_per_layer, eps=cfg.afp_eps)
    info = dict(info)
    info["action_loss"] = float(torch.as_tensor(loss).detach().mean())
    info.update(gl.info())
    return loss + cfg.afp_lam * gl.loss, info


class AFPForward:
    """The training forward both plugin policies share: put it before the LeRobot policy in the bases
    (``class PI05AFPPolicy(AFPForward, PI05Policy)``) and name the afp adapter in ``afp_adapter``."""

    afp_adapter: str = ""  # the afp adapter that reads the policy's attention

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        return afp_forward(self, self.afp_adapter, super().forward, batch, *args, **kwargs)
