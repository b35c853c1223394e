"""Key-frame segmenters: the weight-free ones find the object from a click; SAM 2 runs from a local folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import iou

from afp.annotate.segment import (
    GrabCutSegmenter,
    RandomWalkerSegmenter,
    Sam2Segmenter,
    SegmenterError,
    make_segmenter,
    seed_labels,
)
from afp.annotate.synthetic import prompt_points


@pytest.mark.parametrize("seg", [RandomWalkerSegmenter(), GrabCutSegmenter()], ids=lambda s: s.name)
def test_one_click_finds_the_object(seg, episode) -> None:
    for t in (0, 8):
        gt = episode.masks[t]
        pos = [p for p in prompt_points(gt, n_neg=0)]
        a = seg.segment(episode.frames[t], pos)
        assert a.shape == gt.shape and a.dtype == np.float32
        assert 0.0 <= a.min() and a.max() <= 1.0
        assert iou(a, gt) > 0.85, (seg.name, t, iou(a, gt))
        # continuous, not a binary cut-out: some pixels strictly between 0 and 1, at the edge
        soft = (a > 0.05) & (a < 0.95)
        assert soft.any()


def test_negative_click_removes_a_region(episode) -> None:
    """A positive click on the disk and one on the (different-coloured) distractor merges both; a negative
    click on the distractor takes it back out."""
    seg = RandomWalkerSegmenter()
    img, gt = episode.frames[0], episode.masks[0]
    (x, y, _), = prompt_points(gt, n_neg=0)
    h, w = gt.shape
    sq = (0.8 * w, 0.2 * h)  # distractor square centre at t=0 (synthetic.make_episode)
    both = seg.segment(img, [(x, y, 1), (sq[0], sq[1], 1)])
    assert both[int(sq[1]), int(sq[0])] > 0.5
    fixed = seg.segment(img, [(x, y, 1), (sq[0], sq[1], 0)])
    assert fixed[int(sq[1]), int(sq[0])] < 0.1 and iou(fixed, gt) > 0.85


def test_prior_correction_keeps_the_rest(episode) -> None:
    """A correction key frame starts from the propagated mask: one negative click on a leak removes it."""
    seg = RandomWalkerSegmenter()
    img, gt = episode.frames[4], episode.masks[4]
    leak = gt.copy()
    leak[:12, :48] = 1.0  # a propagated mask that leaked over the table texture, top left
    assert iou(leak, gt) < 0.6
    a = seg.segment(img, [(5.0, 5.0, 0)], prior=leak)
    assert iou(a, gt) > 0.8, iou(a, gt)
    # no click: the prior is kept, up to its edge band (re-decided from the image)
    assert iou(seg.segment(img, [], prior=leak), leak) > 0.8


def test_no_positive_gives_empty(episode) -> None:
    a = RandomWalkerSegmenter().segment(episode.frames[0], [(3.0, 3.0, 0)])
    assert a.max() == 0.0


def test_seed_labels_rules() -> None:
    lab = seed_labels((20, 20), [(10.0, 10.0, 1)])
    assert lab[10, 10] == 1 and lab[0, 0] == 2  # border is background when there is no negative click
    lab = seed_labels((20, 20), [(10.0, 10.0, 1), (2.0, 2.0, 0)], border_background=False)
    assert lab[0, 19] == 0 and lab[2, 2] == 2  # border seeds can be turned off when negatives are given
    lab = seed_labels((20, 20), [(1.0, 10.0, 1)])
    assert lab[10, 0] == 1 and lab[0, 19] == 2  # a click near the border keeps that stretch of border


def test_bad_prompts_are_rejected(episode) -> None:
    with pytest.raises(SegmenterError, match="label 0 or 1"):
        RandomWalkerSegmenter().segment(episode.frames[0], [(1.0, 1.0, 5)])
    with pytest.raises(SegmenterError, match="RGB image"):
        RandomWalkerSegmenter().segment(episode.frames[0][..., 0], [(1.0, 1.0, 1)])
    with pytest.raises(SegmenterError, match="unknown segmenter 'sam3'"):
        make_segmenter("sam3")


def test_sam2_needs_a_local_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(SegmenterError, match="needs a local checkpoint folder"):
        make_segmenter("sam2")
    with pytest.raises(SegmenterError, match="does not exist"):
        make_segmenter("sam2", checkpoint=str(tmp_path / "missing"))
    with pytest.raises(SegmenterError, match="no config.json"):
        make_segmenter("sam2", checkpoint=str(tmp_path))


def test_sam2_tiny_random_model_runs(tiny_sam2: Path, episode) -> None:
    seg = Sam2Segmenter(str(tiny_sam2), device="cpu")
    assert seg.name == "sam2" and seg.checkpoint == str(tiny_sam2)
    a = seg.segment(episode.frames[0], [(40.0, 30.0, 1), (5.0, 5.0, 0)])
    assert a.shape == episode.masks[0].shape and a.dtype == np.float32
    assert np.isfinite(a).all() and 0.0 <= a.min() and a.max() <= 1.0
    b = seg.segment(episode.frames[0], [(40.0, 30.0, 1), (5.0, 5.0, 0), (60.0, 50.0, 1)])
    assert not np.allclose(a, b)  # the prompt reaches the model
