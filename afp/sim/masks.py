"""Ground-truth relevance masks from MuJoCo geom ids.

Relevance is decided per *geom* once per model (a lookup table), then every frame is one gather:
``lut[geom_id + 1]``. A geom is relevant when the name of the body that owns it starts with one of the
task's relevant prefixes (its objects, the robot arm, the gripper). Everything else - table, floor,
walls, the robot's mount, and every OOD distractor - is 0. Soft edges come from a small Gaussian blur
(sigma in pixels scales with image size), so the mask is continuous in [0, 1] as the paper's masker
expects, while object interiors stay at 1 and far background at 0.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

ROBOT_PREFIXES: tuple[str, ...] = ("robot0_", "gripper0_")
"""Bodies of the Panda arm (``robot0_link*``) and its gripper (``gripper0_right_*``); the mount is not relevant."""


def body_names(model) -> list[str]:
    return [model.body(i).name for i in range(model.nbody)]


def geom_relevance_lut(model, relevant_prefixes: Sequence[str]) -> np.ndarray:
    """float32 [ngeom + 1]: entry ``g + 1`` is 1 if geom ``g`` belongs to a relevant body, entry 0 (no geom) is 0."""
    if not relevant_prefixes:
        raise ValueError("relevant_prefixes is empty: a task must name at least one relevant body prefix")
    prefixes = tuple(relevant_prefixes)
    names = body_names(model)
    body_rel = np.array([1.0 if n.startswith(prefixes) else 0.0 for n in names], np.float32)
    lut = np.zeros(model.ngeom + 1, np.float32)
    lut[1:] = body_rel[np.asarray(model.geom_bodyid)]
    return lut


def geoms_with_prefixes(model, prefixes: Iterable[str]) -> np.ndarray:
    """Geom ids whose body name starts with any of ``prefixes`` (for tests and scoring subsets)."""
    prefixes = tuple(prefixes)
    names = body_names(model)
    return np.array([g for g in range(model.ngeom) if names[int(model.geom_bodyid[g])].startswith(prefixes)], np.int64)


def soft_sigma(size: int) -> float:
    """Blur sigma in pixels: 1 px at 128 px, proportional otherwise (so masks look alike at any size)."""
    return max(0.5, size / 128.0)


def hard_mask(geom: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """Binary relevance [H, W] float32 from a geom-id image (-1 = background)."""
    if geom.ndim != 2:
        raise ValueError(f"expected a geom-id image [H, W], got shape {geom.shape}")
    return lut[np.clip(geom, -1, len(lut) - 2) + 1]


def soft_mask(geom: np.ndarray, lut: np.ndarray, sigma: float | None = None) -> np.ndarray:
    """Continuous relevance [H, W] float32 in [0, 1]: the binary mask with Gaussian-blurred edges."""
    import cv2

    m = hard_mask(geom, lut)
    s = soft_sigma(max(m.shape)) if sigma is None else float(sigma)
    if s <= 0:
        return m
    k = int(2 * round(3 * s) + 1)
    out = cv2.GaussianBlur(m, (k, k), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0).astype(np.float32)
