"""Training losses for continuous masks: sigmoid focal + dice + temporal consistency.

Targets are soft (alpha mattes in [0, 1]), so the focal term uses the soft form
``p_t = p y + (1 - p)(1 - y)``, ``alpha_t = alpha y + (1 - alpha)(1 - y)``. Dice adds 1 to numerator
and denominator so an empty target with an empty prediction scores 0 loss. The temporal term compares
frame-to-frame *changes* of prediction and target, penalising flicker the target does not have.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Mean focal loss over all pixels."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t).pow(gamma)
    if alpha >= 0:
        loss = (alpha * target + (1 - alpha) * (1 - target)) * loss
    return loss.mean()


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - (2 sum(p y) + 1) / (sum p + sum y + 1)`` per frame, averaged. Inputs ``[..., H, W]``."""
    p = torch.sigmoid(logits).flatten(-2)
    y = target.flatten(-2)
    return (1 - (2 * (p * y).sum(-1) + 1) / (p.sum(-1) + y.sum(-1) + 1)).mean()


def temporal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE between ``p_{t+1} - p_t`` and ``y_{t+1} - y_t`` over ``[B, T, H, W]``; 0 when T = 1."""
    if logits.shape[1] < 2:
        return logits.sum() * 0.0
    p = torch.sigmoid(logits)
    return F.mse_loss(p[:, 1:] - p[:, :-1], target[:, 1:] - target[:, :-1])


def masker_loss(logits: torch.Tensor, target: torch.Tensor, *, focal_weight: float = 5.0, dice_weight: float = 1.0,
                temporal_weight: float = 1.0, alpha: float = 0.25, gamma: float = 2.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum and its parts (plain floats, ready for logging). ``[B, T, H, W]`` logits and targets."""
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ in shape")
    focal = sigmoid_focal_loss(logits, target, alpha, gamma)
    dice = dice_loss(logits, target)
    temporal = temporal_loss(logits, target)
    total = focal_weight * focal + dice_weight * dice + temporal_weight * temporal
    return total, {"loss": float(total.detach()), "focal": float(focal.detach()), "dice": float(dice.detach()),
                   "temporal": float(temporal.detach())}
