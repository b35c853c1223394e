"""What the sim mask tests look at: one rendered view of the env's current scene, and object interiors."""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from afp.sim.masks import geom_relevance_lut, geoms_with_prefixes, hard_mask, soft_mask
from afp.sim.render import SceneRenderer


def render_view(env, task, camera: str = "agentview", size: int = 96, *, soft: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel geom ids of ``camera`` and the task's relevance mask for them (soft edges, or hard)."""
    model = env.sim.model._model
    renderer = SceneRenderer(model, size, size)
    try:
        geom = renderer.render(env.sim.data._data, camera).geom
    finally:
        renderer.close()
    lut = geom_relevance_lut(model, task.mask_prefixes)
    return geom, (soft_mask(geom, lut) if soft else hard_mask(geom, lut))


def erode(mask: np.ndarray, r: int = 1) -> np.ndarray:
    """Pixels whose whole (2r+1)^2 neighbourhood is in ``mask`` (object interiors, away from soft edges)."""
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out &= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def assert_prefixes_marked(model, geom: np.ndarray, mask: np.ndarray, prefixes: Iterable[str], *, min_pixels: int,
                           stat: Callable[[np.ndarray], float], above: float) -> None:
    """Each prefix's geoms cover at least ``min_pixels`` pixels of the view and ``stat`` of the mask on them
    (``np.median``, ``np.mean``) exceeds ``above``."""
    for prefix in prefixes:
        seen = np.isin(geom, geoms_with_prefixes(model, (prefix,)))
        assert seen.sum() >= min_pixels, f"{prefix} not visible in the agent view"
        assert stat(mask[seen]) > above, f"{prefix} pixels not marked relevant"
