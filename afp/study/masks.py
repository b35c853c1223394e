"""Mask stores derived from the ground truth: the mask-source arms of the study.

* ``eroded`` / ``dilated``: grey-level erosion or dilation with a disc (masks that miss the edges of
  objects, or spill onto the background), as a coarse or careless annotator would give;
* ``noisy``: Gaussian noise per pixel, clipped to [0, 1];
* ``shuffled``: every frame gets the mask of the matching moment of *another* episode (a seeded
  derangement of episodes). The target keeps its statistics (size, shape, a robot in it) but no longer
  says where this frame's objects are: if this arm helps as much as ground truth, the gain was
  regularisation, not grounding;
* ``object_weighted`` (beyond the paper): ``object_weight * objects + robot_weight * robot`` from the
  part masks, so the target asks the policy to look at the task objects more than at itself.

Each derived store is written once, atomically per episode (:class:`afp.mask_store.MaskStore`), and
carries its recipe in its metadata.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from afp.constants import MASK_STORE_DIRNAME
from afp.mask_store import MaskStore
from afp.study import StudyError


def _disc(radius: int) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def morph(masks: torch.Tensor, kind: str, radius: int) -> torch.Tensor:
    """Grey erosion (``kind="erode"``) or dilation of ``[T, H, W]`` masks with a disc of ``radius`` px."""
    import cv2

    fn = cv2.erode if kind == "erode" else cv2.dilate
    k = _disc(radius)
    out = np.stack([fn(m.numpy().astype(np.float32), k) for m in masks])
    return torch.from_numpy(out).clamp(0, 1)


def noisy(masks: torch.Tensor, sigma: float, rng: np.random.Generator) -> torch.Tensor:
    noise = torch.from_numpy(rng.normal(0.0, sigma, size=tuple(masks.shape)).astype(np.float32))
    return (masks + noise).clamp(0, 1)


def derangement(n: int, rng: np.random.Generator) -> list[int]:
    """A seeded permutation of ``range(n)`` with no fixed point (``n >= 2``)."""
    if n < 2:
        raise StudyError("the shuffled-mask control needs at least 2 fine-tuning episodes (data.train_episodes >= 2)")
    while True:
        p = rng.permutation(n).tolist()
        if all(i != j for i, j in enumerate(p)):
            return p


def resample_frames(masks: torch.Tensor, length: int) -> torch.Tensor:
    """``[T', H, W]`` -> ``[length, H, W]``: frame t takes the frame at the same relative time."""
    src = masks.shape[0]
    idx = [round(t * (src - 1) / max(1, length - 1)) for t in range(length)] if length > 1 else [0]
    return masks[idx]


def derive_store(dataset: Path, kind: str, out: Path, params: Any) -> dict[str, Any]:
    """Write the ``kind`` variant of ``dataset``'s ground-truth store into ``out``; return its recipe."""
    gt = MaskStore(dataset / MASK_STORE_DIRNAME)
    episodes = gt.episodes()
    rng = np.random.default_rng([int(params.seed), len(kind)])
    recipe: dict[str, Any] = {"kind": kind, "source": str(dataset / MASK_STORE_DIRNAME), "seed": params.seed}
    if kind == "object_weighted":
        from afp.sim.tasks import PARTS_DIRNAME

        roots = {p: dataset / PARTS_DIRNAME / p for p in ("objects", "robot")}
        missing = [p for p, r in roots.items() if not (r / "index.json").exists()]
        if missing:
            raise StudyError(f"{dataset} has no part masks {missing}: collect it with parts (objects, robot) for object_weighted")
        parts = {p: MaskStore(r) for p, r in roots.items()}
        recipe.update(object_weight=params.object_weight, robot_weight=params.robot_weight)
    perm = derangement(len(episodes), rng) if kind == "shuffled" else None
    if perm is not None:
        recipe["episode_from"] = {str(episodes[i]): episodes[j] for i, j in enumerate(perm)}
    if kind in ("eroded", "dilated"):
        recipe["radius_px"] = params.erode_px if kind == "eroded" else params.dilate_px
    if kind == "noisy":
        recipe["sigma"] = params.noise_sigma
    store = MaskStore(out, create=True)
    for i, ep in enumerate(episodes):
        masks = gt.read_episode(ep)
        new: dict[str, torch.Tensor] = {}
        for cam, m in masks.items():
            if kind == "eroded":
                new[cam] = morph(m, "erode", params.erode_px)
            elif kind == "dilated":
                new[cam] = morph(m, "dilate", params.dilate_px)
            elif kind == "noisy":
                new[cam] = noisy(m, params.noise_sigma, rng)
            elif kind == "shuffled":
                new[cam] = resample_frames(gt.read_episode(episodes[perm[i]])[cam], m.shape[0])
            elif kind == "object_weighted":
                o, r = parts["objects"].read_episode(ep)[cam], parts["robot"].read_episode(ep)[cam]
                new[cam] = (params.object_weight * o + params.robot_weight * r).clamp(0, 1)
            else:
                raise StudyError(f"unknown mask source {kind!r}")
        store.write_episode(ep, new)
    store.set_meta(**{k: v for k, v in recipe.items()}, episode_seeds=gt.meta.get("episode_seeds"))
    return recipe
