"""One episode: build the env, run the expert with cameras off, replay the states to render frames + masks.

Recording simulator states and rendering afterwards is the fast path: a scripted rollout runs at
~100 steps/s with cameras off, and frames (and masks) are rendered only for episodes that succeeded.
Replaying a state (``set_state_from_flattened`` + ``forward``) reproduces the kinematics exactly, so the
replayed frame is the frame the robot would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from afp.sim.backend import import_robosuite
from afp.sim.tasks import TaskSpec

STATE_NAMES: tuple[str, ...] = (
    "eef_x", "eef_y", "eef_z", "eef_qw", "eef_qx", "eef_qy", "eef_qz", "gripper_q0", "gripper_q1",
)  # fmt: skip
ACTION_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "dax", "day", "daz", "grip")


def make_env(task: TaskSpec):
    """The task's robosuite env (afp scene control mixed in), cameras off; reset it with ``afp_reset``."""
    import_robosuite()
    from afp.sim.envs import scene_env_class

    base, kwargs = task.env_factory()
    cls = scene_env_class(base)
    cls.afp_keepout_bodies = task.keepout_bodies
    cls.afp_exclude_distractors = task.exclude_distractors
    kwargs = dict(kwargs, horizon=task.horizon)
    return cls(**kwargs)


def robot_state(env) -> np.ndarray:
    """float32 [9]: eef position, eef orientation (w, x, y, z) and the two gripper finger joints."""
    import mujoco

    d = env.sim.data._data
    site = env.robots[0].eef_site_id["right"]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[site])
    robot = env.robots[0]
    gq = d.qpos[robot._ref_gripper_joint_pos_indexes["right"]]
    return np.concatenate([d.site_xpos[site], quat, gq]).astype(np.float32)


@dataclass
class EpisodeRecord:
    """What a cameras-off rollout leaves: per step the state before acting, the action, the success."""

    task: str
    setting: str
    seed: int
    sim_states: np.ndarray  # [T, n] flattened MuJoCo states (time, qpos, qvel)
    robot_states: np.ndarray  # [T, 9]
    actions: np.ndarray  # [T, 7]
    success: bool
    steps_to_success: int | None = None
    phases: list[str] = field(default_factory=list)


def run_expert(env, task: TaskSpec, seed: int, setting: str, *, extra_steps: int = 10) -> EpisodeRecord:
    """Roll out the scripted expert from the seed's scene until success (+ a few settling steps) or horizon."""
    from afp.sim.experts import Sim

    env.afp_reset(seed, setting)
    sim = Sim(env)
    expert = task.expert_factory(sim)
    states, robot, actions, phases = [], [], [], []
    success_at = None
    for t in range(task.horizon):
        states.append(env.sim.get_state().flatten())
        robot.append(robot_state(env))
        a = expert.act(sim)
        actions.append(a.astype(np.float32))
        phases.append(expert.phase)
        env.step(a)
        if success_at is None and env._check_success():
            success_at = t + 1
        if success_at is not None and t + 1 >= success_at + extra_steps:
            break
    success = bool(env._check_success())
    return EpisodeRecord(
        task=task.name, setting=setting, seed=int(seed), sim_states=np.asarray(states), robot_states=np.asarray(robot),
        actions=np.asarray(actions), success=success, steps_to_success=success_at, phases=phases,
    )  # fmt: skip


def replay_frames(env, record: EpisodeRecord, cameras: Sequence[str], size: int, *, masks: bool = True,
                  parts: dict[str, Sequence[str]] | None = None, part_masks: dict | None = None):
    """Render ``{camera: uint8 [T, H, W, 3]}`` and (if ``masks``) ``{camera: float32 [T, H, W]}`` soft masks.

    With ``parts`` (name -> body prefixes) and ``masks``, ``part_masks`` is filled with
    ``{part: {camera: float32 [T, H, W]}}``: one soft mask per part from the same segmentation render."""
    from afp.sim.masks import geom_relevance_lut, soft_mask
    from afp.sim.render import SceneRenderer
    from afp.sim.tasks import get_task

    task = get_task(record.task)
    model = env.sim.model._model
    renderer = SceneRenderer(model, size, size)
    lut = geom_relevance_lut(model, task.mask_prefixes)
    part_luts = {k: geom_relevance_lut(model, v) for k, v in (parts or {}).items()} if masks else {}
    T = len(record.sim_states)
    rgb = {c: np.empty((T, size, size, 3), np.uint8) for c in cameras}
    out_masks = {c: np.empty((T, size, size), np.float32) for c in cameras} if masks else {}
    if part_masks is not None:
        part_masks.update({k: {c: np.empty((T, size, size), np.float32) for c in cameras} for k in part_luts})
    try:
        for t, s in enumerate(record.sim_states):
            env.sim.set_state_from_flattened(s)
            env.sim.forward()
            for c in cameras:
                f = renderer.render(env.sim.data._data, c, segmentation=masks)
                rgb[c][t] = f.rgb
                if masks:
                    out_masks[c][t] = soft_mask(f.geom, lut)
                    if part_masks is not None:
                        for k, plut in part_luts.items():
                            part_masks[k][c][t] = soft_mask(f.geom, plut)
    finally:
        renderer.close()
    return rgb, out_masks
