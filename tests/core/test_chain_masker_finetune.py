"""The whole AFP loop on small data: `afp masker train` -> `afp masks predict` -> `afp finetune --masks`."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from afp.cli.main import app
from afp.mask_store import MaskStore

TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]


def test_masker_train_predict_then_finetune_with_predicted_masks(toy_dataset, tmp_path):
    runner = CliRunner()
    run = tmp_path / "masker"
    r = runner.invoke(app, ["masker", "train", "--data", str(toy_dataset), "--out", str(run), "--preset", "small",
                            "--text-encoder", "hashing", "--max-steps", "3", "--batch-size", "2", "--no-progress",
                            "--set", "model.num_frames=3", "--set", "data.short_side=32", "--set", "data.val_fraction=0.5"])
    assert r.exit_code == 0, r.output
    store = tmp_path / "predicted"
    r = runner.invoke(app, ["masks", "predict", "--model", str(run), "--dataset", str(toy_dataset), "--out", str(store),
                            "--no-progress"])
    assert r.exit_code == 0, r.output
    s = MaskStore(store)
    assert s.episodes() == [0, 1, 2, 3] and set(s.cameras) == {"top", "wrist"}
    out = tmp_path / "policy_run"
    r = runner.invoke(app, ["finetune", "--adapter", "act", "--dataset", str(toy_dataset), "--masks", str(store),
                            "-o", str(out), "--steps", "2", "--batch-size", "2", "--no-progress", "--set", "afp.lam=1",
                            "--set", "log_every=1", *sum([["--set", x] for x in TINY_ACT], [])])
    assert r.exit_code == 0, r.output
    assert str(store) in r.output  # the run says which masks it used
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(row["afp_loss"] >= 0 for row in rows)
