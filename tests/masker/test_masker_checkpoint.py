"""Checkpoints: round trip, corrupt and mismatched files refused with clear errors, exact resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from afp.masker.checkpoint import MaskerCheckpointError, load_masker, load_state, save_checkpoint
from afp.masker.config import load_train_config, preset
from afp.masker.model import AFPMasker
from afp.masker.train import train


def _saved(tmp_path: Path) -> tuple[AFPMasker, Path]:
    torch.manual_seed(0)
    cfg = preset("small", text_dim=16, text_encoder="hashing", num_frames=2)
    model = AFPMasker(cfg).eval()
    with torch.no_grad():  # make the zero-initialised layers non-trivial so the round trip means something
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    return model, save_checkpoint(tmp_path / "ckpt", model, cfg, extra={"note": "test"})


def test_round_trip_gives_identical_outputs(tmp_path: Path):
    model, path = _saved(tmp_path)
    loaded, meta = load_masker(path)
    assert meta["note"] == "test" and meta["model"]["d_model"] == 64
    x, e = torch.rand(1, 2, 3, 32, 32), torch.nn.functional.normalize(torch.randn(1, 16), dim=-1)
    torch.testing.assert_close(loaded(x, e), model(x, e), rtol=0, atol=0)
    loaded2, _ = load_masker(path / "model.safetensors")  # the weights file also works
    torch.testing.assert_close(loaded2(x, e), model(x, e), rtol=0, atol=0)


def test_corrupt_weights_are_refused(tmp_path: Path):
    _, path = _saved(tmp_path)
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(MaskerCheckpointError, match="corrupt"):
        load_masker(path)


def test_mismatched_config_is_refused(tmp_path: Path):
    _, path = _saved(tmp_path)
    meta = json.loads((path / "masker.json").read_text())
    meta["model"]["d_model"] = 32
    meta["model"]["gn_groups"] = 8
    (path / "masker.json").write_text(json.dumps(meta))
    with pytest.raises(MaskerCheckpointError, match="does not match the model built from its config: .*shape mismatches"):
        load_masker(path)


def test_missing_config_and_foreign_files_are_refused(tmp_path: Path):
    _, path = _saved(tmp_path)
    (path / "masker.json").unlink()
    with pytest.raises(MaskerCheckpointError, match="no masker.json beside it"):
        load_masker(path)
    with pytest.raises(MaskerCheckpointError, match="not a masker checkpoint"):
        load_masker(tmp_path / "nothing_here")
    other = tmp_path / "other"
    other.mkdir()
    (other / "model.safetensors").write_bytes(b"")
    (other / "masker.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(MaskerCheckpointError, match="not an afp masker checkpoint"):
        load_masker(other)


def _cfg(root: Path, out: Path, max_steps: int):
    return load_train_config(None, [
        "preset=small", "model.text_encoder=hashing", "model.num_frames=2", f"data.root={root}", "data.short_side=24",
        "data.val_fraction=0", "batch_size=2", "epochs=3", f"max_steps={max_steps}", f"out_dir={out}", "progress=false",
        "lr=1e-3", "lr_backbone=1e-3", "bn_recalibration_batches=0", "lr_drop_epochs=[1]", "log_every=1",
        "keep_checkpoints=2",
    ])


def test_resume_is_exact(tmp_path: Path, paper_root: Path):
    """2 steps + resume to 5 (crossing an epoch boundary and an lr drop) == 5 steps straight."""
    full = train(_cfg(paper_root, tmp_path / "full", 5))
    part = train(_cfg(paper_root, tmp_path / "part", 2))
    assert part.steps == 2
    # What a SIGKILL inside a later save leaves (save_checkpoint's temporary name): the resume from the
    # older checkpoint removes it and is still exact.
    killed = tmp_path / "part" / "checkpoints" / ".tmp_step_0000004_4242"
    killed.mkdir()
    (killed / "model.safetensors").write_bytes(b"\0" * 10)
    resumed = train(_cfg(paper_root, tmp_path / "part", 5), resume=True)
    assert not killed.exists()
    assert resumed.steps == 5 and full.steps == 5
    a, b = load_state(full.checkpoint), load_state(resumed.checkpoint)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    log = [json.loads(x) for x in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3, 4, 5]
    # Epoch-end checkpoints at steps 2 and 4 plus the final one at 5: only the newest two are kept.
    assert sorted(p.name for p in (tmp_path / "full" / "checkpoints").iterdir()) == ["step_0000004", "step_0000005"]


def test_resume_with_a_different_model_is_refused(tmp_path: Path, paper_root: Path):
    train(_cfg(paper_root, tmp_path / "run", 1))
    cfg = _cfg(paper_root, tmp_path / "run", 2)
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"n_points": 3})})
    with pytest.raises(MaskerCheckpointError, match="model config differs"):
        train(cfg, resume=True)
    with pytest.raises(MaskerCheckpointError, match="no checkpoints to resume from"):
        train(_cfg(paper_root, tmp_path / "fresh", 1), resume=True)
