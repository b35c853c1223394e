"""The docs figure: every registered task's scene at reset, ID and OOD side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def scene_image(task_name: str, setting: str, seed: int, camera: str, size: int) -> np.ndarray:
    """uint8 [size, size, 3]: ``camera`` at the reset state of the seed's scene."""
    from afp.sim.episode import make_env
    from afp.sim.render import SceneRenderer
    from afp.sim.tasks import get_task

    env = make_env(get_task(task_name))
    try:
        env.afp_reset(seed, setting)
        r = SceneRenderer(env.sim.model._model, size, size)
        try:
            return r.render(env.sim.data._data, camera, segmentation=False).rgb
        finally:
            r.close()
    finally:
        env.close()


def task_gallery(out: str | Path, tasks: Sequence[str], *, seed: int = 0, camera: str = "agentview", size: int = 256) -> Path:
    """Write a PNG grid: one row per task, columns ID and OOD, labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from afp.sim.tasks import get_task

    fig, axes = plt.subplots(len(tasks), 2, figsize=(6, 3 * len(tasks)), squeeze=False)
    for row, name in enumerate(tasks):
        for col, setting in enumerate(("id", "ood")):
            ax = axes[row][col]
            ax.imshow(scene_image(name, setting, seed, camera, size))
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(setting.upper())
            if col == 0:
                ax.set_ylabel(get_task(name).title)
    fig.suptitle(f"afp sim tasks ({camera}, seed {seed})")
    fig.tight_layout(rect=(0, 0, 1, 0.985))  # keep the column titles clear of the suptitle
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
