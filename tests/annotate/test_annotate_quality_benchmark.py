"""The quality benchmark runs on synthetic episodes and on a LeRobot dataset with a mask store."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch
from annotate_helpers import make_lerobot_dataset

from afp.annotate.synthetic import make_episode
from afp.mask_store import MaskStore

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "annotate_quality.py"


def _load():
    spec = importlib.util.spec_from_file_location("annotate_quality", BENCH)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_synthetic_run_scores_propagation_above_copying(tmp_path: Path) -> None:
    bench = _load()
    out = tmp_path / "q.json"
    assert bench.main(["--episodes", "2", "--frames", "12", "--size", "64x80",
                       "--backends", "random-walker+flow,random-walker+copy,sam2+flow", "--json", str(out),
                       "--markdown", str(tmp_path / "q.md"), "--png", str(tmp_path / "q.png")]) == 0
    rows = {r["backend"]: r for r in json.loads(out.read_text())["rows"]}
    flow, copy = rows["random-walker+flow"], rows["random-walker+copy"]
    assert flow["episodes"] == 2 and flow["frames"] == 24
    assert flow["iou"] > 0.8 and flow["iou"] > copy["iou"] + 0.2
    assert 0 < flow["soft_iou"] <= 1 and flow["seconds_per_frame"] > 0
    assert rows["sam2+flow"]["note"].startswith("unavailable") and "checkpoint" in rows["sam2+flow"]["note"]
    assert "| random-walker+flow |" in (tmp_path / "q.md").read_text()
    from PIL import Image

    assert Image.open(tmp_path / "q.png").size[1] > 4 * 64  # image, truth and the two available backends


def test_dataset_and_mask_store_input(tmp_path: Path) -> None:
    bench = _load()
    ep = make_episode(10, (48, 64), seed=4)
    root = make_lerobot_dataset(tmp_path / "ds", [ep.frames[:5], ep.frames[5:]])
    store = MaskStore(root / "afp_masks", create=True)
    store.write_episode(0, {"front": torch.from_numpy(ep.masks[:5])})
    store.write_episode(1, {"front": torch.from_numpy(ep.masks[5:])})
    out = tmp_path / "q.json"
    assert bench.main(["--dataset", str(root), "--masks", str(root / "afp_masks"), "--camera", "front",
                       "--backends", "random-walker+flow", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["episodes"] == 2 and row["frames"] == 10
    assert [e["episode"] for e in row["per_episode"]] == ["episode_000000/front", "episode_000001/front"]
    assert row["iou"] > 0.8
    assert np.isfinite(row["soft_iou"])
