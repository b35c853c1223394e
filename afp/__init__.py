"""afp: Artificial Foveated Perception — ground a robot policy's visual attention during fine-tuning.

The public library API (stable names for custom trainers)::

    from afp import get_adapter, pool_mask_to_grid, afp_loss, afp_backward
    out = adapter.forward(policy, batch)                     # action loss + a-bar [B, N_img]
    w = pool_mask_to_grid(masks, out.grid)                   # masks -> token grid, same resize/pad
    stats = afp_backward(out.action_loss, afp_loss(out.attention, w), params, lam=0.1)
    optimizer.step()

Importing afp stays light: no transformers, lerobot or robosuite until an adapter is built.
"""

from __future__ import annotations

from afp import metrics  # noqa: E402  (light: numpy + torch; POT is imported inside emd)
from afp.grounding import GroundingLoss, afp_loss, pool_mask_to_grid
from afp.pcgrad import PCGradStats, afp_backward
from afp.plugins import get_adapter, list_adapters
from afp.protocol import AdapterOutput, ImageFit, PolicyAdapter, TokenGrid, ViewGrid

__version__ = "0.1.0"

__all__ = [
    "AdapterOutput",
    "GroundingLoss",
    "ImageFit",
    "PCGradStats",
    "PolicyAdapter",
    "TokenGrid",
    "ViewGrid",
    "afp_backward",
    "afp_loss",
    "get_adapter",
    "list_adapters",
    "metrics",
    "pool_mask_to_grid",
]
