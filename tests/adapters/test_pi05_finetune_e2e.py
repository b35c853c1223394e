"""``afp finetune --adapter pi05`` end to end: AFP + PCGrad, both losses fall, resume, reload with LeRobot's from_pretrained."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from vla_e2e import finetune_then_resume, lerobot_action
from vla_fixtures import one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_finetune_pi05_with_pcgrad_resumes_and_reloads(tmp_path: Path) -> None:
    out = tmp_path / "run"
    finetune_then_resume("pi05", out, 10, 20)
    from afp_adapters.pi05.tiny import load_tiny_sizes, tiny_pi05

    with tiny_pi05(load_tiny_sizes(out / "policy")):  # tiny sizes only; loading is LeRobot's own
        policy, action = lerobot_action(out / "policy")
    assert type(policy).__name__ == "PI05Policy" and action.shape == (1, 2) and torch.isfinite(action).all()
