"""Shared helpers for the SmolVLA / pi0.5 adapter tests: one tiny two-camera dataset per test process.

Imported by the test modules (tests/adapters has no __init__, so pytest puts this folder on sys.path).
The dataset is afp's own toy dataset (two 48x48 cameras, masks as features and as a store), written
once into a temporary folder that is removed at exit.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from toy_fixtures import SeededToy, one_thread  # noqa: F401 (fixture)

CAMERAS = ("observation.images.top", "observation.images.wrist")


SEED = 3


toy_dataset, toy_meta, raw_batch = SeededToy(SEED).helpers()


def select_action_on_frame(policy: torch.nn.Module, pre: Any, post: Any, frame_index: int) -> torch.Tensor:
    """LeRobot's own inference on one toy-dataset frame: ``post(select_action(pre(obs)))`` from a reset policy
    under seed 0 (afp's mask features are not policy inputs)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset("local/toy", root=toy_dataset(), video_backend="pyav")[frame_index]
    obs = {k: v for k, v in frame.items() if k.startswith("observation.") and "afp_mask" not in k}
    obs["task"] = frame["task"]
    policy.eval()
    policy.reset()
    torch.manual_seed(0)
    return post(policy.select_action(pre(obs)))


def masks_of(raw: dict[str, Any], cameras: list[str]) -> dict[str, torch.Tensor]:
    return {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in cameras}


def reference_probs(q: torch.Tensor, k: torch.Tensor, allowed: torch.Tensor | None, additive: torch.Tensor | None,
                    scale: float) -> torch.Tensor:
    """Full attention probabilities in float64 from ``q [B,H,L,d]``, ``k [B,Hk,S,d]`` (GQA by repeat_interleave)."""
    q64, k64 = q.double(), k.double().repeat_interleave(q.shape[1] // k.shape[1], dim=1)
    scores = q64 @ k64.transpose(-1, -2) * scale
    if additive is not None:
        scores = scores + additive.double()
    if allowed is not None:
        scores = scores.masked_fill(~allowed, -math.inf)
    return torch.softmax(scores, dim=-1)


def image_columns(n_per_camera: int, n_cameras: int, gap: int = 0, lead: int = 0) -> torch.Tensor:
    """Key positions of consecutive cameras' image tokens (``lead`` tokens before, ``gap`` after each)."""
    cols = [torch.arange(n_per_camera) + i * (lead + n_per_camera + gap) + lead for i in range(n_cameras)]
    return torch.cat(cols)


ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
