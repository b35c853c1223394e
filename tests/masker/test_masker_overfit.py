"""The real architecture (small preset) can fit a tiny synthetic clip set: Soft-IoU > 0.9 on it.

64 px frames, two episodes with different targets and backgrounds, T = 2, 80 steps (~30 s on one core).
Seed fixed (0); Soft-IoU is ``sum(XY) / sum(X + Y - XY)`` per frame (``afp.metrics.soft_iou``).
"""

from __future__ import annotations

from pathlib import Path

from afp.masker.config import load_train_config
from afp.masker.synthetic import write_paper_layout
from afp.masker.train import train


def test_overfits_tiny_clip_set(tmp_path: Path):
    root = write_paper_layout(tmp_path / "data", scenarios=2, episodes=1, n_frames=4, size=(64, 64), seed=1)
    cfg = load_train_config(None, [
        "preset=small", "model.text_encoder=hashing", "model.num_frames=2", f"data.root={root}", f"data.val_root={root}",
        "data.short_side=64", "data.speed_min=1", "data.speed_max=1", "data.clips_per_episode=4", f"out_dir={tmp_path / 'run'}",
        "epochs=20", "batch_size=2", "lr=2e-3", "lr_backbone=2e-3", "lr_offsets_mult=1", "grad_clip=1.0",
        "lr_drop_epochs=[15]", "val_every=10", "save_every=100", "progress=false", "seed=0",
    ])
    result = train(cfg)
    assert result.steps == 80
    first_val = next(r for r in result.history if r["kind"] == "val")
    assert result.val["soft_iou"] > 0.9, result.val
    assert result.val["mae"] < 0.02
    assert set(result.val["per_scenario"]) == {"scene_0", "scene_1"}
    assert all(v["soft_iou"] > 0.85 for v in result.val["per_scenario"].values())
    losses = [r["loss"] for r in result.history if r["kind"] == "train"]
    assert losses[-1] < 0.3 * losses[0]
    assert first_val["step"] == 40
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
