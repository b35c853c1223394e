"""Lift with a shortcut cue: a task built to tempt a policy into looking at the wrong thing.

In the ID scenes (the training distribution) a large yellow cylinder, the *cue*, always stands at the
same offset from the red cube. A policy can then find the cube by finding the cue, which is bigger and
easier to see: a spurious correlation, exactly the kind of shortcut AFP is meant to discourage. The cue
is not task-relevant, so the ground-truth mask leaves it out. In the OOD scenes the cue stands somewhere
else (never at its ID offset, never near the cube) and the usual 3-5 random distractors are added; a
policy that learnt the shortcut reaches for where the cube "should" be.

``reach_cue`` is the short-horizon variant on the same scenes: bring the open gripper down onto the cube
(success: the grip point within ``REACH_TOLERANCE`` of the cube's centre), no grasp and no lift. It asks the
same question (find the cube, or find the cue) of a policy with far less to learn.

The task layout (cube pose, robot noise) of seed s is the same in ID and OOD, as for every task.
The cube's range (+-5 cm) is narrower than ``lift``'s (+-10 cm) so that a small policy trained for
minutes on a CPU can learn the task at all (``afp demo`` uses it); the cue's offset is larger than that
range, so cube and cue never touch.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from afp.sim.taskspec import TaskSpec, base_kwargs

CUBE_RANGE = (-0.05, 0.05)  # metres, x and y around the table centre: narrower than `lift` (see the docstring)
CUE_OFFSET = (0.0, 0.13)  # metres from the cube's centre, ID scenes only
CUE_SIZE = (0.025, 0.05)  # radius, half height
CUE_MIN_DISTANCE_OOD = 0.11  # from the cube and from the ID offset position
CUE_STREAM = 3  # scene_rng stream of the OOD cue placement (0-2 are the layout and distractors)
REACH_TOLERANCE = 0.025  # metres, grip point to cube centre, for reach_cue's success


@lru_cache(maxsize=None)
def lift_cue_class() -> type:
    from afp.sim.backend import import_robosuite

    import_robosuite()
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.models.objects import CylinderObject

    class LiftCue(Lift):
        def _load_model(self) -> None:
            super()._load_model()
            self.cue = CylinderObject(name="cue", size=list(CUE_SIZE), rgba=[0.95, 0.8, 0.1, 1], density=2000.0)
            self.model.merge_objects([self.cue])

        def _setup_references(self) -> None:
            super()._setup_references()
            self.cue_body_id = self.sim.model.body_name2id(self.cue.root_body)

        def _reset_internal(self) -> None:
            super()._reset_internal()
            self.sim.forward()  # body positions are stale until the new qpos is propagated
            cube = self.sim.data.body_xpos[self.cube_body_id]
            xy = cue_position(getattr(self, "_afp_setting", "id"), getattr(self, "_afp_seed", 0), cube[:2],
                              np.asarray(self.table_offset[:2]))
            z = self.table_offset[2] + CUE_SIZE[1] + 0.002
            self.sim.data.set_joint_qpos(self.cue.joints[0], np.array([xy[0], xy[1], z, 1.0, 0.0, 0.0, 0.0]))
            self.sim.forward()

    return LiftCue


@lru_cache(maxsize=None)
def reach_cue_class() -> type:
    class ReachCue(lift_cue_class()):
        def _check_success(self) -> bool:
            grip = self.sim.data.site_xpos[self.robots[0].eef_site_id["right"]]
            cube = self.sim.data.body_xpos[self.cube_body_id]
            return bool(np.linalg.norm(grip - cube) < REACH_TOLERANCE)

    return ReachCue


def cue_position(setting: str, seed: int, cube_xy: np.ndarray, table_xy: np.ndarray) -> np.ndarray:
    """ID (and ood_distractors): the fixed offset from the cube. OOD (and ood_cue): a seeded spot away
    from both the cube and that offset."""
    from afp.sim.scene import moves_cue, scene_rng

    cube_xy = np.asarray(cube_xy, float)
    at_offset = cube_xy + np.asarray(CUE_OFFSET)
    if not moves_cue(setting):
        return at_offset

    rng = scene_rng(seed, CUE_STREAM)
    for _ in range(1000):
        xy = np.asarray(table_xy, float) + rng.uniform([-0.18, -0.25], [0.12, 0.25])
        if np.linalg.norm(xy - cube_xy) >= CUE_MIN_DISTANCE_OOD and np.linalg.norm(xy - at_offset) >= CUE_MIN_DISTANCE_OOD:
            return xy
    raise RuntimeError("no OOD cue position found")  # cannot happen for the table and ranges above


def _expert(sim):
    from afp.sim.tasks import _lift_expert  # the registry imports this module: import it lazily

    return _lift_expert(sim)


def _reach_expert(sim):
    from afp.sim.experts import OPEN, Phase, PhaseMachine, above
    from afp.sim.tasks import _cube_yaw

    cube = lambda s: s.body_pos("cube_main")  # noqa: E731
    return PhaseMachine(
        [
            Phase("approach", above(cube, 0.10), OPEN, yaw=_cube_yaw("cube_main"), tol=0.015),
            Phase("descend", cube, OPEN, tol=0.01, max_steps=40, speed=0.3),
        ]
    )


def _kwargs():
    from afp.sim.envs import uniform_sampler

    kw = base_kwargs()
    kw["placement_initializer"] = uniform_sampler("ObjectSampler", None, list(CUBE_RANGE), list(CUBE_RANGE), (0, 0, 0.8))
    return kw


def _env():
    return lift_cue_class(), _kwargs()


def _reach_env():
    return reach_cue_class(), _kwargs()


TASK = TaskSpec(
    name="lift_cue",
    title="Lift (shortcut cue)",
    instruction="lift the red cube",
    horizon=120,
    relevant_prefixes=("cube_",),
    keepout_bodies=("cube_main", "cue_main"),
    env_factory=_env,
    expert_factory=_expert,
    init_distribution=(
        "cube xy uniform in +-0.05 m, yaw uniform; ID: a yellow cylinder (not relevant) always 0.13 m "
        "to the cube's +y side; OOD: the cylinder >= 0.11 m from the cube and from that offset, plus 3-5 distractors"
    ),
)

REACH_TASK = TaskSpec(
    name="reach_cue",
    title="Reach (shortcut cue)",
    instruction="touch the red cube",
    horizon=80,  # the expert succeeds after 43-51 steps (seeds 0-11)
    relevant_prefixes=("cube_",),
    keepout_bodies=("cube_main", "cue_main"),
    env_factory=_reach_env,
    expert_factory=_reach_expert,
    init_distribution=TASK.init_distribution + "; success: the open gripper's grip point within 0.025 m of the cube's centre",
)

TASKS_DEFINED = (TASK, REACH_TASK)
