"""``afp finetune --adapter smolvla`` end to end: AFP + PCGrad, both losses fall, resume, native reload."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from vla_e2e import lerobot_action, read_log, run_finetune


def test_finetune_smolvla_with_pcgrad_resumes_and_reloads(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run_finetune("smolvla", out, steps=20)
    assert (out / "checkpoints").exists() and (out / "policy" / "model.safetensors").exists()
    run_finetune("smolvla", out, steps=40, resume=True)
    rows = read_log(out)
    assert [r["step"] for r in rows] == list(range(5, 45, 5))
    first, last = rows[0], rows[-1]
    print(f"smolvla e2e: action_loss {first['action_loss']:.4f} -> {last['action_loss']:.4f}, "
          f"afp_loss {first['afp_loss']:.4f} -> {last['afp_loss']:.4f}, "
          f"projections {last['projections_total']}/{last['step']}")
    assert last["action_loss"] < first["action_loss"]
    assert last["afp_loss"] < first["afp_loss"]
    assert all("cosine" in r and "projection_rate" in r for r in rows)  # PCGrad statistics are logged
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 40
    policy, action = lerobot_action(out / "policy")
    assert type(policy).__name__ == "SmolVLAPolicy" and action.shape == (1, 2) and torch.isfinite(action).all()
