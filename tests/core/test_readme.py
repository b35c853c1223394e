"""The README's custom-trainer snippet is executed, so it cannot rot."""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch.utils.data import default_collate

ROOT = Path(__file__).resolve().parents[2]


def _snippet(heading: str) -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split(heading, 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_custom_trainer_snippet_runs(toy_dataset):
    import afp
    from afp.data import MaskedLeRobotDataset, load_metadata

    meta = load_metadata(str(toy_dataset))
    adapter = afp.get_adapter("act")
    probe = adapter.build_policy(meta)
    ds = MaskedLeRobotDataset(str(toy_dataset), cameras=adapter.camera_keys(probe),
                              delta_timestamps=adapter.delta_timestamps(probe, meta))
    loader = [default_collate([ds[i] for i in range(j, j + 2)]) for j in (0, 2)]
    ns = {"torch": torch, "dataset_meta": meta, "loader": loader}
    exec(compile(_snippet("### In your own training loop"), "README.md", "exec"), ns)
    assert ns["stats"].g_act_norm > 0 and -1 <= ns["stats"].cosine <= 1


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    assert "bash scripts/test.sh" in readme
    assert "bash scripts/test.sh" in (ROOT / ".ci" / "run").read_text()
