"""Helpers shared by the annotate tests (a uniquely named module: several test folders have a conftest)."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from afp.annotate.launch import LaunchOptions, create_app
from afp.annotate.server import make_server, url_of


def iou(a: np.ndarray, b: np.ndarray) -> float:
    x, y = a > 0.5, b > 0.5
    union = (x | y).sum()
    return float((x & y).sum() / union) if union else 1.0


def make_lerobot_dataset(root: Path, episodes: list[np.ndarray]) -> Path:
    """A real LeRobot v3 dataset (image features, no video encoding) with two cameras."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    h, w = episodes[0].shape[1:3]
    feats = {
        "observation.images.front": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = LeRobotDataset.create("local/afp_annotate_test", fps=10, features=feats, root=root, use_videos=False,
                                video_backend="pyav")
    for frames in episodes:
        for f in frames:
            ds.add_frame({"observation.images.front": f, "observation.images.wrist": 255 - f,
                          "observation.state": np.zeros(2, np.float32), "action": np.zeros(2, np.float32),
                          "task": "pick the red disk"})
        ds.save_episode()
    ds.finalize()
    return root


class Client:
    def __init__(self, source: Path, out: Path, **kw) -> None:
        self.app = create_app(LaunchOptions(source=source, out=out, **kw))
        self.server = make_server(self.app, port=0)
        self.url = url_of(self.server)
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()

    def raw(self, path: str, body: bytes | None = None, headers: dict | None = None) -> tuple[int, bytes, str]:
        req = urllib.request.Request(self.url + path.lstrip("/"), data=body, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, r.read(), r.headers.get("Content-Type", "")
        except urllib.error.HTTPError as e:
            return e.code, e.read(), e.headers.get("Content-Type", "")

    def get(self, path: str) -> dict:
        status, body, _ = self.raw(path)
        data = json.loads(body)
        data["_status"] = status
        return data

    def post(self, path: str, obj: dict) -> dict:
        status, body, _ = self.raw(path, json.dumps(obj).encode(), {"Content-Type": "application/json"})
        data = json.loads(body)
        data["_status"] = status
        return data
