"""A LeRobot dataset as the source: choose episode and camera in the page, save into the dataset's mask
store, and turn that store into ``observation.afp_mask.<camera>`` features with ``afp.masker.predict``."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from annotate_helpers import Client, iou, make_lerobot_dataset

from afp.annotate.synthetic import make_episode, prompt_points
from afp.mask_store import MaskStore


def test_lerobot_episode_camera_choice_and_mask_features(tmp_path: Path) -> None:
    ep = make_episode(12, (48, 64), seed=5, occluder=False)  # this test is about formats, not occlusion
    parts = [(0, 6), (6, 12)]
    root = make_lerobot_dataset(tmp_path / "ds", [ep.frames[a:b] for a, b in parts])
    c = Client(root, tmp_path / "labels")
    try:
        st = c.get("/api/state")
        assert st["choices"] == {"episodes": 2, "cameras": ["front", "wrist"]}
        assert st["session"]["source"]["episode"] == 0 and st["session"]["source"]["camera"] == "front"
        assert st["session"]["mask_store"] == str((root / "afp_masks").resolve())
        r = c.post("/api/open", {"episode": 7, "camera": "front"})
        assert r["session"] is None and "episode 7 not in dataset" in r["error"]
        for e, (a, b) in enumerate(parts):
            s = c.post("/api/open", {"episode": e, "camera": "front"})["session"]
            assert s["n_frames"] == b - a and s["episode"] == f"episode_{e:06d}_front"
            for x, y, lab in prompt_points(ep.masks[a]):
                assert c.post("/api/points", {"frame": 0, "layer": "L1", "x": x, "y": y, "label": lab})["ok"]
            job = c.post("/api/propagate", {})["job"]
            while job["state"] == "running":
                time.sleep(0.1)
                job = c.get(f"/api/jobs/{job['id']}")
            assert job["state"] == "done", job
            saved = c.post("/api/save", {"mask_store": True})["saved"]
            assert saved["mask_store"].endswith(f"episode_{e:06d}.safetensors")
    finally:
        c.close()
    store = MaskStore(root / "afp_masks")
    assert store.episodes() == [0, 1] and store.cameras == {"front": [48, 64]}
    for e, (a, b) in enumerate(parts):
        got = store.read_episode(e)["front"].numpy()
        assert np.mean([iou(p, g) for p, g in zip(got, ep.masks[a:b])]) > 0.8

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from afp.masker.predict import write_masks_into_dataset

    out = write_masks_into_dataset(root, root / "afp_masks", tmp_path / "ds_with_masks", progress=False)
    ds = LeRobotDataset("local/ds_with_masks", root=out, video_backend="pyav")
    assert ds.meta.features["observation.afp_mask.front"]["shape"] in ((1, 48, 64), [1, 48, 64])
    item = ds[8]  # episode 1, frame 2
    m = item["observation.afp_mask.front"]
    assert tuple(m.shape) == (1, 48, 64)
    assert iou(m[0].numpy(), ep.masks[8]) > 0.8
