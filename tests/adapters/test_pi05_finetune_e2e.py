"""``afp finetune --adapter pi05`` end to end: AFP + PCGrad, both losses fall, resume, reload with LeRobot's from_pretrained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from vla_fixtures import one_thread  # noqa: F401 (fixture)
from vla_e2e import lerobot_action, read_log, run_finetune

pytestmark = pytest.mark.usefixtures("one_thread")


def test_finetune_pi05_with_pcgrad_resumes_and_reloads(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run_finetune("pi05", out, steps=10)
    assert (out / "checkpoints").exists() and (out / "policy" / "model.safetensors").exists()
    run_finetune("pi05", out, steps=20, resume=True)
    rows = read_log(out)
    assert [r["step"] for r in rows] == list(range(5, 25, 5))
    first, last = rows[0], rows[-1]
    print(f"pi05 e2e: action_loss {first['action_loss']:.4f} -> {last['action_loss']:.4f}, "
          f"afp_loss {first['afp_loss']:.4f} -> {last['afp_loss']:.4f}, "
          f"projections {last['projections_total']}/{last['step']}")
    assert last["action_loss"] < first["action_loss"]
    assert last["afp_loss"] < first["afp_loss"]
    assert all("cosine" in r and "projection_rate" in r for r in rows)  # PCGrad statistics are logged
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 20
    from afp_adapters.tiny.pi05 import load_tiny_sizes, tiny_pi05

    with tiny_pi05(load_tiny_sizes(out / "policy")):  # tiny sizes only; loading is LeRobot's own
        policy, action = lerobot_action(out / "policy")
    assert type(policy).__name__ == "PI05Policy" and action.shape == (1, 2) and torch.isfinite(action).all()
