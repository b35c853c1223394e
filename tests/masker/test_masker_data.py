"""Readers for the three sources (paper layout, LeRobot with mask features, LeRobot + mask store) and clips."""

from __future__ import annotations

import random
import shutil
from pathlib import Path

import pytest
import torch

from afp.mask_store import MaskStore
from afp.masker.config import DataConfig
from afp.masker.data import TrainClips, ValWindows, collate, split_episodes, window_indices
from afp.masker.sources import DataSourceError, read_paper_layout, read_source
from afp.masker.synthetic import synthetic_episode


def test_paper_layout(paper_root: Path):
    eps = read_source(paper_root)  # auto-detected: no meta/info.json
    assert [e.name for e in eps] == ["scene_0/ep_000", "scene_0/ep_001", "scene_1/ep_000", "scene_1/ep_001"]
    assert {e.scenario for e in eps} == {"scene_0", "scene_1"}
    assert eps[0].instruction == "pick up the red disc" and eps[2].instruction == "pick up the green disc"
    img, mask = eps[0].load(2)
    assert img.shape == (3, 40, 56) and mask.shape == (40, 56)
    assert 0 <= mask.min() and mask.max() <= 1 and 0 < mask.mean() < 0.5
    assert eps[0].load_foreground is not None
    # The mask is where the target disc is: red there.
    red = img[0] - img[1:].mean(0)
    assert red[mask > 0.9].mean() > red[mask < 0.1].mean() + 0.3


def test_paper_layout_errors(tmp_path: Path, paper_root: Path):
    with pytest.raises(DataSourceError, match="no episodes"):
        read_paper_layout(tmp_path)
    bad = tmp_path / "bad"
    shutil.copytree(paper_root / "scene_0", bad / "scene_0")
    next((bad / "scene_0" / "ep_000" / "alpha").iterdir()).unlink()
    with pytest.raises(DataSourceError, match="6 images but 5 alpha"):
        read_paper_layout(bad)


def test_paper_layout_without_task_file(tmp_path: Path):
    from afp.masker.synthetic import write_paper_layout

    root = write_paper_layout(tmp_path / "d", scenarios=1, episodes=1, n_frames=2, size=(16, 16), task_file=False)
    (ep,) = read_paper_layout(root)
    assert ep.instruction is None
    batch = collate([TrainClips([ep], DataConfig(short_side=16), 2, 0).get(0, 0)], "default prompt")
    assert batch["prompts"] == ["default prompt"] and batch["has_text"].tolist() == [0.0]


def test_lerobot_with_mask_features(lerobot_feature_root: Path):
    eps = read_source(lerobot_feature_root)
    assert [(e.episode_index, e.camera) for e in eps] == [(0, "top"), (0, "wrist"), (1, "top"), (1, "wrist")]
    assert eps[0].instruction == "pick up the red disc" and eps[2].instruction == "pick up the green disc"
    img, mask = eps[1].load(3)
    frames, masks, _ = synthetic_episode(6, 40, 56, seed=4 * 1000 + 0 * 10 + 1, target="red")  # what was written
    torch.testing.assert_close(mask, torch.from_numpy(masks[3]))
    torch.testing.assert_close(img, torch.from_numpy(frames[3]).permute(2, 0, 1).float() / 255, atol=1e-6, rtol=0)
    only = read_source(lerobot_feature_root, cameras=["wrist"])
    assert {e.camera for e in only} == {"wrist"}
    with pytest.raises(DataSourceError, match="unknown cameras"):
        read_source(lerobot_feature_root, cameras=["side"])


def test_lerobot_with_mask_store(lerobot_store_root: Path, tmp_path: Path):
    """Also the shape of ``afp sim collect`` exports: a LeRobot v3 dataset with ``afp_masks`` beside it."""
    eps = read_source(lerobot_store_root, "lerobot")
    assert len(eps) == 3 and all(e.camera == "front" and e.n_frames == 7 for e in eps)
    store = MaskStore(lerobot_store_root / "afp_masks")
    _, mask = eps[2].load(6)
    torch.testing.assert_close(mask, store.get(2, 6, "front"))
    with pytest.raises(DataSourceError, match="mask store .* not found"):
        read_source(lerobot_store_root, mask_store=tmp_path / "nowhere")


def test_lerobot_video_dataset(lerobot_video_root: Path):
    eps = read_source(lerobot_video_root)
    assert [(e.episode_index, e.n_frames) for e in eps] == [(0, 5), (1, 5)]
    img, mask = eps[1].load(4)
    frames, masks, _ = synthetic_episode(5, 32, 48, seed=6 * 1000 + 1 * 10 + 0, target="green")
    torch.testing.assert_close(mask, torch.from_numpy(masks[4]))  # masks are exact (parquet float32)
    err = (img - torch.from_numpy(frames[4]).permute(2, 0, 1).float() / 255).abs().mean()
    assert err < 0.06  # frames went through a lossy video codec


def test_lerobot_without_masks_is_refused(tmp_path: Path):
    from afp.masker.synthetic import write_lerobot

    root = write_lerobot(tmp_path / "nomask", episodes=1, n_frames=2, size=(16, 16), masks="none")
    with pytest.raises(DataSourceError, match="no episode has masks"):
        read_source(root)


def test_clip_sampling_is_deterministic_with_speed_and_reversal(paper_root: Path):
    eps = read_paper_layout(paper_root)
    cfg = DataConfig(short_side=32, short_side_min=24, speed_min=0.5, speed_max=2.0, reverse_prob=0.5)
    clips = TrainClips(eps, cfg, num_frames=4, seed=7)
    a, b = clips.get(3, epoch=2), clips.get(3, epoch=2)
    torch.testing.assert_close(a.frames, b.frames)
    assert a.frames.shape == (4, 3, 32, 32) and a.masks.shape == (4, 32, 32)
    rng = random.Random(0)
    seen_reversed = seen_repeat = seen_skip = False
    for _ in range(200):
        idx = clips.frame_indices(6, rng)
        assert len(idx) == 4 and all(0 <= i < 6 for i in idx)
        steps = [b - a for a, b in zip(idx, idx[1:])]
        seen_reversed |= all(s <= 0 for s in steps) and any(s < 0 for s in steps)
        seen_repeat |= any(s == 0 for s in steps)
        seen_skip |= any(abs(s) >= 2 for s in steps)
    assert seen_reversed and seen_repeat and seen_skip


def test_recomposite_changes_background_only(paper_root: Path):
    eps = read_paper_layout(paper_root)
    plain = TrainClips(eps, DataConfig(short_side=40, crop=False, recomposite_prob=0.0), 2, seed=1).get(0, 0)
    mixed = TrainClips(eps, DataConfig(short_side=40, crop=False, recomposite_prob=1.0), 2, seed=1).get(0, 0)
    torch.testing.assert_close(plain.masks, mixed.masks)
    inside = plain.masks > 0.99
    outside = plain.masks < 0.01
    torch.testing.assert_close(plain.frames.permute(1, 0, 2, 3)[:, inside], mixed.frames.permute(1, 0, 2, 3)[:, inside])
    assert (plain.frames.permute(1, 0, 2, 3)[:, outside] - mixed.frames.permute(1, 0, 2, 3)[:, outside]).abs().mean() > 0.02


def test_windows_cover_every_frame_once():
    for n, t in [(1, 5), (5, 5), (7, 5), (12, 5), (3, 1)]:
        covered = []
        for idx, keep in window_indices(n, t):
            assert len(idx) == t
            covered += idx[keep:]
        if n >= t:
            assert covered == list(range(n))  # each frame scored exactly once, in order
        else:
            assert set(covered) == set(range(n))  # short episode: the last frame repeats


def test_val_windows_and_split(paper_root: Path):
    eps = read_paper_layout(paper_root)
    train, val = split_episodes(eps, 0.5, seed=0)
    assert len(train) == 2 and len(val) == 2
    assert {e.scenario for e in val} == {"scene_0", "scene_1"}  # held out per scenario
    windows = ValWindows(val, short_side=20, num_frames=4)
    assert len(windows) == 4  # 6 frames -> windows [0..3], [2..5] keeping 4..5
    clip, keep = windows.get(1)
    assert keep == 2 and clip.frames.shape == (4, 3, 20, 28)
