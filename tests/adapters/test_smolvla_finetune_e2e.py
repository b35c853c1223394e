"""``afp finetune --adapter smolvla`` end to end: AFP + PCGrad, both losses fall, resume, native reload."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from vla_e2e import finetune_then_resume, lerobot_action, read_log, run_finetune
from vla_fixtures import one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_finetune_smolvla_with_pcgrad_resumes_and_reloads(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rows = finetune_then_resume("smolvla", out, 15, 30)
    policy, action = lerobot_action(out / "policy")
    assert type(policy).__name__ == "SmolVLAPolicy" and action.shape == (1, 2) and torch.isfinite(action).all()
    # Resume is exact. Checkpoints hold the trained weights only, so this also shows the frozen VLM comes
    # back identical from the seeded rebuild.
    straight = tmp_path / "straight"
    run_finetune("smolvla", straight, steps=30)
    from safetensors.torch import load_file

    a, b = load_file(out / "policy" / "model.safetensors"), load_file(straight / "policy" / "model.safetensors")
    assert a.keys() == b.keys()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    keys = ("step", "action_loss", "afp_loss", "cosine", "projections_total")
    assert [[r[k] for k in keys] for r in read_log(straight)] == [[r[k] for k in keys] for r in rows]
