"""End to end: `afp finetune --adapter act` on the built-in two-camera dataset (real lerobot ACT, tiny)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from afp.checkpoint import CheckpointError
from afp.cli.main import app
from afp.config import load_config
from afp.trainer import finetune

TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]


def _cfg(dataset: Path, out: Path, steps: int, *extra: str):
    return load_config(options={"adapter": "act", "dataset": str(dataset), "output_dir": str(out), "steps": steps,
                                "batch_size": 4}, sets=[*TINY_ACT, "afp.lam=10", "log_every=2", "save_every=3", *extra])


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_overfit_run_lowers_action_and_afp_losses_and_logs_pcgrad(toy_dataset, tmp_path):
    out = tmp_path / "run"
    res = finetune(_cfg(toy_dataset, out, 30, "optim.lr=1e-3", "log_every=5", "save_every=15"), progress=False)
    rows = _rows(out)
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30]
    first, last = rows[0], rows[-1]
    assert last["action_loss"] < first["action_loss"]
    assert last["afp_loss"] < first["afp_loss"]
    for r in rows:
        assert -1 <= r["cosine"] <= 1 and 0 <= r["projection_rate"] <= 1
        assert r["empty_mask_samples"] == 0 and "projections_total" in r
    assert (out / "curves.png").stat().st_size > 10_000
    assert res.policy_dir == out / "policy" and (out / "policy" / "config.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 30 and 0 <= summary["projection_rate"] <= 1


def test_resume_continues_exactly(toy_dataset, tmp_path):
    straight = tmp_path / "straight"
    finetune(_cfg(toy_dataset, straight, 6), progress=False)
    split = tmp_path / "split"
    r1 = finetune(_cfg(toy_dataset, split, 6), progress=False, stop_after=3)
    assert r1.interrupted and r1.steps_done == 3
    r2 = finetune(_cfg(toy_dataset, split, 6), progress=False, resume=True)
    assert r2.steps_done == 6 and not r2.interrupted
    a = load_file(str(straight / "checkpoints" / "step_00000006" / "trainable.safetensors"))
    b = load_file(str(split / "checkpoints" / "step_00000006" / "trainable.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [r["step"] for r in _rows(split)] == [2, 4, 6]


def test_corrupt_or_mismatched_checkpoints_are_refused(toy_dataset, tmp_path):
    out = tmp_path / "run"
    finetune(_cfg(toy_dataset, out, 6), progress=False, stop_after=3)
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        finetune(_cfg(toy_dataset, out, 6), progress=False)
    with pytest.raises(CheckpointError, match="does not match this run"):
        finetune(_cfg(toy_dataset, out, 6, "policy.dim_model=16"), progress=False, resume=True)
    with pytest.raises(CheckpointError, match="configuration changed"):
        finetune(_cfg(toy_dataset, out, 6, "afp.lam=1"), progress=False, resume=True)
    ckpt = out / "checkpoints" / "step_00000003" / "trainable.safetensors"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt"):
        finetune(_cfg(toy_dataset, out, 6), progress=False, resume=True)


def test_saved_policy_runs_with_lerobot_alone(toy_dataset, tmp_path):
    out = tmp_path / "run"
    finetune(_cfg(toy_dataset, out, 3), progress=False)
    code = textwrap.dedent(f"""
        import sys, torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        path = {str(out / 'policy')!r}
        cfg = PreTrainedConfig.from_pretrained(path)
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg).eval()
        pre, post = make_pre_post_processors(cfg, pretrained_path=path)
        ds = LeRobotDataset("local/toy", root={str(toy_dataset)!r}, video_backend="pyav")
        item = ds[0]
        obs = {{k: v.unsqueeze(0) for k, v in item.items() if k.startswith("observation.") and "afp_mask" not in k}}
        obs["task"] = [item["task"]]
        with torch.no_grad():
            action = post(policy.select_action(pre(obs)))
        assert action.shape == (1, 2), action.shape
        assert not any(m == "afp" or m.startswith("afp.") for m in sys.modules), "afp was imported"
        print("OK", action.tolist())
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1].startswith("OK")


def test_direct_finetuning_needs_no_masks(toy_dataset, tmp_path):
    res = finetune(_cfg(toy_dataset, tmp_path / "direct", 2, "afp.mode=off", "masks=none"), progress=False)
    assert "afp_loss" not in _rows(tmp_path / "direct")[-1] and res.steps_done == 2


def test_cli_errors_are_clear(toy_dataset, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["finetune", "--adapter", "nope", "--dataset", str(toy_dataset), "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unknown adapter" in r.output
    r = runner.invoke(app, ["finetune", "--adapter", "act", "--dataset", str(toy_dataset), "--set", "afp.mode=up"])
    assert r.exit_code == 2 and "afp.mode" in r.output
    r = runner.invoke(app, ["finetune", "--adapter", "act", "--dataset", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "not found" in r.output
    r = runner.invoke(app, ["finetune", "--adapter", "act", "--dataset", str(toy_dataset), "-o", str(tmp_path / "y"),
                            "--resume", *sum([["--set", s] for s in TINY_ACT], [])])
    assert r.exit_code == 2 and "no checkpoint" in r.output
    r = runner.invoke(app, ["finetune", "--adapter", "act", "--dataset", str(toy_dataset), "-o", str(tmp_path / "z"),
                            "--masks", str(tmp_path / "nostore"), *sum([["--set", s] for s in TINY_ACT], [])])
    assert r.exit_code == 2 and "not a mask store" in r.output


def test_cli_end_to_end_with_mask_features(toy_dataset, tmp_path):
    out = tmp_path / "cli"
    args = ["finetune", "--adapter", "act", "--dataset", str(toy_dataset), "-o", str(out), "--steps", "2",
            "--batch-size", "2", "--masks", "feature", "--no-progress", *sum([["--set", s] for s in TINY_ACT], [])]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "configuration" in r.output and "lam: 0.1" in r.output
    assert (out / "policy" / "model.safetensors").exists() and (out / "config.yaml").exists()


def test_monitoring_measures_afp_loss_without_changing_the_direct_run(toy_dataset, tmp_path):
    """afp.monitor logs L_AFP for a direct run (for comparison curves) and must not alter its training."""
    plain, watched = tmp_path / "plain", tmp_path / "watched"
    finetune(_cfg(toy_dataset, plain, 4, "afp.mode=off"), progress=False)
    finetune(_cfg(toy_dataset, watched, 4, "afp.mode=off", "afp.monitor=true"), progress=False)
    assert all("afp_loss" not in r for r in _rows(plain))
    rows = _rows(watched)
    assert all(r["afp_loss"] > 0 and "cosine" not in r for r in rows)
    a = load_file(str(plain / "checkpoints" / "step_00000004" / "trainable.safetensors"))
    b = load_file(str(watched / "checkpoints" / "step_00000004" / "trainable.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_bf16_autocast_runs_and_changes_the_arithmetic(toy_dataset, tmp_path):
    """``amp=bf16`` runs the forward under bfloat16 autocast: the run trains (finite losses) and its weights
    differ from the float32 run with the same seed (so autocast was really on)."""
    fp32, bf16 = tmp_path / "fp32", tmp_path / "bf16"
    finetune(_cfg(toy_dataset, fp32, 3), progress=False)
    finetune(_cfg(toy_dataset, bf16, 3, "amp=bf16"), progress=False)
    rows = _rows(bf16)
    assert rows and all(torch.isfinite(torch.tensor(r["action_loss"])) for r in rows)
    a = load_file(str(fp32 / "checkpoints" / "step_00000003" / "trainable.safetensors"))
    b = load_file(str(bf16 / "checkpoints" / "step_00000003" / "trainable.safetensors"))
    assert a.keys() == b.keys() and any(not torch.equal(a[k], b[k]) for k in a)
    assert all(v.dtype == torch.float32 for v in b.values())  # parameters stay float32; only the forward is bf16
