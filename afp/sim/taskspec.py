"""What a benchmark task is (:class:`TaskSpec`) and the robosuite settings every task shares.

Its own module, free of the registry, so that task modules (``afp.sim.task_*``) and the registry
(``afp.sim.tasks``, which imports them) can import it in any order without an import cycle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from afp.sim.masks import ROBOT_PREFIXES

DEFAULT_CAMERAS: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
CONTROL_FREQ = 20
PANDA_START_YAW = np.pi / 2  # eef yaw of robosuite's Panda at its home pose


@dataclass(frozen=True)
class TaskSpec:
    name: str
    title: str
    instruction: str
    horizon: int
    relevant_prefixes: tuple[str, ...]  # body-name prefixes of the task objects (the robot is added)
    keepout_bodies: tuple[str, ...]  # bodies OOD distractors must keep clear of
    env_factory: Callable[[], tuple[type, dict[str, Any]]] = field(repr=False)
    expert_factory: Callable[[Any], Any] = field(repr=False)  # Sim -> PhaseMachine
    exclude_distractors: tuple[str, ...] = ()
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    init_distribution: str = ""

    @property
    def mask_prefixes(self) -> tuple[str, ...]:
        """Everything that counts as relevant in the ground-truth mask: task objects, arm, gripper."""
        return self.relevant_prefixes + ROBOT_PREFIXES


def base_kwargs() -> dict[str, Any]:
    """robosuite env arguments shared by every task: Panda, cameras off, no shaping, never done early."""
    return dict(
        robots="Panda",
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=False,
        reward_shaping=False,
        control_freq=CONTROL_FREQ,
        ignore_done=True,
        hard_reset=False,
    )
