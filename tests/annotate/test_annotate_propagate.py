"""Propagation: the weight-free flow backend follows a moving, partly occluded object; key frames bound it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from annotate_helpers import iou

from afp.annotate.propagate import (
    FlowPropagator,
    KeyFrame,
    PropagationError,
    Sam2VideoPropagator,
    make_propagator,
    propagator_names,
    register_propagator,
)
from afp.annotate.segment import GrabCutSegmenter, RandomWalkerSegmenter
from afp.annotate.synthetic import make_episode, prompt_points


def _key(seg, ep, t: int) -> KeyFrame:
    pts = prompt_points(ep.masks[t], seed=t)
    return KeyFrame(seg.segment(ep.frames[t], pts), tuple(pts))


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_flow_follows_moving_occluded_disk(method: str) -> None:
    ep = make_episode(16, (72, 96), seed=1)
    seg = RandomWalkerSegmenter()
    prop = FlowPropagator(seg, method=method)
    ticks: list[tuple[int, int]] = []
    out = prop.propagate(lambda i: ep.frames[i], 16, {0: _key(seg, ep, 0)}, lambda d, t, m: ticks.append((d, t)))
    assert out.shape == ep.masks.shape and out.dtype == np.float32
    scores = [iou(o, g) for o, g in zip(out, ep.masks)]
    assert np.mean(scores) > 0.85 and min(scores) > 0.6, np.round(scores, 2)
    assert ticks[-1][0] == ticks[-1][1] == 15  # progress reaches 100%


def test_pure_warping_would_drift_but_resegmentation_does_not() -> None:
    """Without re-segmentation (identity segmenter) the occluder drags the mask away: the design's point."""
    ep = make_episode(16, (72, 96), seed=1)
    seg = RandomWalkerSegmenter()

    class WarpOnly:
        name = "warp-only"

        def segment(self, image, points, prior=None, seeds=None):
            return np.zeros(image.shape[:2], np.float32) if prior is None else prior

    key = {0: _key(seg, ep, 0)}
    full = FlowPropagator(seg).propagate(lambda i: ep.frames[i], 16, key)
    warp = FlowPropagator(WarpOnly()).propagate(lambda i: ep.frames[i], 16, key)
    s_full = np.mean([iou(o, g) for o, g in zip(full, ep.masks)])
    s_warp = np.mean([iou(o, g) for o, g in zip(warp, ep.masks)])
    assert s_full > s_warp + 0.05, (s_full, s_warp)


def test_key_frames_bound_the_redo() -> None:
    """A correction on frame 10 changes frames 6..15 (after the earlier key frame 5) but not 0..5."""
    ep = make_episode(16, (72, 96), seed=2)
    seg = GrabCutSegmenter()
    prop = FlowPropagator(seg)
    read = lambda i: ep.frames[i]  # noqa: E731
    cache: dict = {}
    keys = {0: _key(seg, ep, 0), 5: _key(seg, ep, 5)}
    first = prop.propagate(read, 16, keys, cache=cache)
    calls: list[int] = []
    orig = prop.run_chain

    def counting(read_frame, start, stop, key, tick=None):
        calls.append(abs(start - stop) - 1)
        return orig(read_frame, start, stop, key, tick)

    prop.run_chain = counting  # type: ignore[method-assign]
    keys2 = dict(keys)
    keys2[10] = _key(seg, ep, 10)
    second = prop.propagate(read, 16, keys2, cache=cache)
    np.testing.assert_array_equal(first[:6], second[:6])
    assert sum(calls) == 4 + 4 + 5  # 5->10, 10->5 and 10->end recomputed; 0->5, 5->0 came from the cache
    np.testing.assert_array_equal(second[10], keys2[10].alpha)
    assert np.mean([iou(o, g) for o, g in zip(second, ep.masks)]) > 0.85


def test_errors_and_registry() -> None:
    seg = RandomWalkerSegmenter()
    with pytest.raises(PropagationError, match="no key frame"):
        FlowPropagator(seg).propagate(lambda i: np.zeros((8, 8, 3), np.uint8), 4, {})
    with pytest.raises(PropagationError, match="outside the episode"):
        FlowPropagator(seg).propagate(lambda i: np.zeros((8, 8, 3), np.uint8), 4, {7: KeyFrame(np.zeros((8, 8), np.float32))})
    with pytest.raises(PropagationError, match="unknown flow method"):
        FlowPropagator(seg, method="lk")
    with pytest.raises(PropagationError, match="unknown propagator 'magic'"):
        make_propagator("magic", seg)
    with pytest.raises(PropagationError, match="not an afp dependency"):
        make_propagator("matanyone", seg, checkpoint="x")
    with pytest.raises(PropagationError, match="local checkpoint"):
        make_propagator("sam2-video", seg)
    register_propagator("test-flow-copy", lambda segmenter, checkpoint=None, **_: FlowPropagator(segmenter, name="test-flow-copy"))
    assert "test-flow-copy" in propagator_names() and make_propagator("test-flow-copy", seg).name == "test-flow-copy"


def test_sam2_video_tiny_random_model_runs(tiny_sam2_video: Path) -> None:
    ep = make_episode(6, (48, 64), seed=0)
    prop = Sam2VideoPropagator(str(tiny_sam2_video), device="cpu")
    keys = {2: KeyFrame(ep.masks[2], ()), 4: KeyFrame(ep.masks[4], ())}
    seen: list[int] = []
    out = prop.propagate(lambda i: ep.frames[i], 6, keys, lambda d, t, m: seen.append(d))
    assert out.shape == (6, 48, 64) and np.isfinite(out).all() and 0 <= out.min() and out.max() <= 1
    np.testing.assert_array_equal(out[2], ep.masks[2])  # key frames keep the annotator's alpha
    assert seen and max(seen) == 6  # frames 2..5 forward, then 2..0 backward: every frame visited


def test_matanyone_hook_plumbing(tmp_path: Path, monkeypatch) -> None:
    """The hook's own work (frames and first-frame mask written, the alpha video read back, frames before
    the first key frame run in reverse) against a stand-in package with MatAnyone's public call shape.

    The stand-in is not MatAnyone (which users install themselves and afp never ships): its
    ``process_video`` writes, for every input frame, the given mask shifted right by the frame number,
    so the test can tell order and direction apart.
    """
    pkg = tmp_path / "fake_site" / "matanyone"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text('''
import cv2, numpy as np
from pathlib import Path
class InferenceCore:
    def __init__(self, path):
        self.path = path
    def process_video(self, input_path, mask_path, output_path, **kw):
        frames = sorted(Path(input_path).glob("*.png"))
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        out = Path(output_path); out.mkdir(parents=True, exist_ok=True)
        h, w = mask.shape
        vw = cv2.VideoWriter(str(out / "pha.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
        for i, _ in enumerate(frames):
            vw.write(cv2.cvtColor(np.roll(mask, i, axis=1), cv2.COLOR_GRAY2BGR))
        vw.release()
        return str(out / "fgr.avi"), str(out / "pha.avi")
''')
    monkeypatch.syspath_prepend(str(pkg.parent))
    monkeypatch.delitem(sys.modules, "matanyone", raising=False)  # and removed again after the test
    from afp.annotate.propagate import MatAnyonePropagator

    frames = np.zeros((6, 32, 48, 3), np.uint8)
    key = np.zeros((32, 48), np.float32)
    key[8:24, 10:20] = 1.0
    prop = make_propagator("matanyone", RandomWalkerSegmenter(), checkpoint=str(tmp_path / "ckpt.pth"))
    assert isinstance(prop, MatAnyonePropagator)
    out = prop.propagate(lambda i: frames[i], 6, {2: KeyFrame(key, ())})
    assert out.shape == (6, 32, 48)
    np.testing.assert_array_equal(out[2], key)
    for t in (3, 5):  # forward from the key frame: shifted by t - 2
        assert iou(out[t], np.roll(key, t - 2, axis=1)) > 0.9
    assert iou(out[0], np.roll(key, 2, axis=1)) > 0.9  # backward: frame 0 is 2 steps from the key frame
    sys.modules.pop("matanyone", None)
