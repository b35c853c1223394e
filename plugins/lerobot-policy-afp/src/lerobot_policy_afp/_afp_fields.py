"""The AFP options both plugin configs add, and the forward that adds the weighted AFP loss."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

MASK_PREFIX = "observation.afp_mask."


def drop_mask_features(features: dict[str, Any]) -> None:
    """Mask features are supervision for L_AFP, never policy inputs (and must not be normalised)."""
    for key in [k for k in features if k.startswith(MASK_PREFIX)]:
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


def afp_forward(policy: Any, adapter: Any, parent_forward: Any, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
    """``parent_forward`` under attention capture, plus ``afp_lam * L_AFP`` when training with masks."""
    from afp.grounding import afp_loss, pool_mask_to_grid

    masks = {k[len(MASK_PREFIX):]: batch[k] for k in list(batch) if k.startswith(MASK_PREFIX)}
    batch = {k: v for k, v in batch.items() if not k.startswith(MASK_PREFIX)}
    cfg = policy.config
    if not policy.training or cfg.afp_lam == 0:
        return parent_forward(batch, *args, **kwargs)
    grid = adapter.token_grid(policy, batch)
    missing = [v.camera for v in grid.views if v.camera.split(".")[-1] not in masks]
    if missing:
        raise ValueError(
            f"afp_lam={cfg.afp_lam} needs relevance masks as dataset features "
            f"{[MASK_PREFIX + c.split('.')[-1] for c in missing]}; the batch has none for {missing}"
        )
    masks = {c: (m[:, -1] if m.dim() == 5 else m) for c, m in masks.items()}  # observation history -> current
    with adapter._capture(policy, grid, batch) as probes:  # noqa: SLF001 - the adapter's own capture
        loss, info = parent_forward(batch, *args, **kwargs)
    attention = probes.stacked() if cfg.afp_per_layer else probes.mean()
    w = pool_mask_to_grid(masks, grid).to(device=attention.device)
    gl = afp_loss(attention, w, reduction=cfg.afp_reduction, per_layer=cfg.afp_per_layer, eps=cfg.afp_eps)
    info = dict(info)
    info["action_loss"] = float(torch.as_tensor(loss).detach().mean())
    info.update(gl.info())
    return loss + cfg.afp_lam * gl.loss, info
