"""Loss terms on hand-checkable cases."""

from __future__ import annotations

import math

import pytest
import torch

from afp.masker.losses import dice_loss, masker_loss, sigmoid_focal_loss, temporal_loss


def test_focal_matches_formula_on_one_pixel():
    logit, y = torch.tensor([0.3]), torch.tensor([0.8])
    p = 1 / (1 + math.exp(-0.3))
    ce = -(0.8 * math.log(p) + 0.2 * math.log(1 - p))
    pt = p * 0.8 + (1 - p) * 0.2
    expected = (0.25 * 0.8 + 0.75 * 0.2) * ce * (1 - pt) ** 2
    assert sigmoid_focal_loss(logit, y).item() == pytest.approx(expected, rel=1e-6)


def test_dice_perfect_and_empty():
    y = torch.zeros(1, 1, 4, 4)
    y[..., 1:3, 1:3] = 1
    perfect = torch.where(y > 0, torch.tensor(30.0), torch.tensor(-30.0))
    assert dice_loss(perfect, y).item() == pytest.approx(0.0, abs=1e-6)
    empty = torch.zeros(1, 1, 4, 4)
    assert dice_loss(torch.full((1, 1, 4, 4), -30.0), empty).item() == pytest.approx(0.0, abs=1e-6)
    assert dice_loss(-perfect, y).item() > 0.9


def test_temporal_term_only_penalises_changes_the_target_lacks():
    y = torch.rand(2, 3, 5, 5)
    logits = torch.logit(y.clamp(0.01, 0.99))
    assert temporal_loss(logits, y.clamp(0.01, 0.99)).item() == pytest.approx(0.0, abs=1e-10)
    shifted = logits + 2.0  # a constant offset keeps frame-to-frame changes similar, flicker does not
    flicker = logits.clone()
    flicker[:, 1] += 4.0
    assert temporal_loss(flicker, y) > temporal_loss(shifted, y)
    assert temporal_loss(logits[:, :1], y[:, :1]).item() == 0.0


def test_weighted_sum_and_shape_check():
    logits, y = torch.randn(2, 3, 6, 6), torch.rand(2, 3, 6, 6)
    total, parts = masker_loss(logits, y, focal_weight=5, dice_weight=1, temporal_weight=1)
    assert total.item() == pytest.approx(5 * parts["focal"] + parts["dice"] + parts["temporal"], rel=1e-5)
    with pytest.raises(ValueError, match="differ in shape"):
        masker_loss(logits, y[:, :2])
