"""Kitchen D1: the scene builds, success needs the whole sequence, the expert solves it, masks cover it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sim_views import assert_prefixes_marked, erode, render_view

from afp.sim.episode import make_env, run_expert
from afp.sim.masks import ROBOT_PREFIXES, geoms_with_prefixes
from afp.sim.scene import DISTRACTOR_PREFIX
from afp.sim.task_kitchen import KITCHEN, POT_HALF_HEIGHT
from afp.sim.tasks import get_task

SIZE = 64


@pytest.fixture(scope="module")
def kitchen():
    task = get_task("kitchen_d1")
    env = make_env(task)
    yield task, env
    env.close()


def _settle(env, steps: int = 15) -> None:
    for _ in range(steps):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # hold still, gripper open


def _put(env, obj, pos, yaw: float = 0.0) -> None:
    quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    env.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([pos, quat]))
    env.sim.data.set_joint_qvel(obj.joints[0], np.zeros(6))
    env.sim.forward()


def test_module_import_is_light():
    code = "import sys, afp.sim.task_kitchen as k; assert k.TASK.name == 'kitchen_d1'; assert 'robosuite' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_registered_and_unsolved_at_reset(kitchen):
    task, env = kitchen
    assert get_task("Kitchen D1") is task and task.horizon > 0 and "stove" in task.instruction
    env.afp_reset(0, "id")
    names = {env.sim.model._model.body(i).name for i in range(env.sim.model._model.nbody)}
    assert set(task.keepout_bodies) <= names and "stove_knob_main" in names
    assert env.stove_off and not env.stove_on and not env.cooked and not env.was_on
    assert not env.bread_in_pot() and not env.pot_on_plate() and not env.pot_on_burner()
    assert not env._check_success()
    # D1: the layout really changes with the seed
    pot0 = env.sim.data.body_xpos[env.pot_body_id].copy()
    env.afp_reset(1, "id")
    assert np.linalg.norm(env.sim.data.body_xpos[env.pot_body_id][:2] - pot0[:2]) > 0.01


def test_success_needs_the_whole_sequence(kitchen):
    """The served end state alone is not success: the stove must have been on under the pot, then off."""
    task, env = kitchen
    env.afp_reset(2, "id")
    plate = env.sim.data.body_xpos[env.plate_body_id].copy()
    served = plate + np.array([0.0, 0.0, KITCHEN["plate_half"][2] + POT_HALF_HEIGHT + 0.002])
    bread_in = served + np.array([0.0, 0.0, -POT_HALF_HEIGHT + 2 * KITCHEN["pot"]["floor_half_height"] + KITCHEN["bread_half"][2] + 0.002])

    _put(env, env.pot, served)
    _put(env, env.bread, bread_in)
    _settle(env)
    assert env.bread_in_pot() and env.pot_on_plate() and env.stove_off
    assert not env._check_success(), "never cooked: the stove was not on under the pot"

    # cook: the pot on the burner with the switch pushed to on
    burner = env.burner_top() + np.array([0.0, 0.0, POT_HALF_HEIGHT + 0.002])
    _put(env, env.pot, burner)
    _put(env, env.bread, plate + np.array([0.0, 0.0, 0.05]))
    env.sim.data.set_joint_qpos(env.knob_joint, KITCHEN["knob_travel"])
    env.sim.forward()
    _settle(env)
    assert env.stove_on and env.pot_on_burner() and env.cooked

    # served with the bread, but the stove left on: not yet
    _put(env, env.pot, served)
    _put(env, env.bread, bread_in)
    _settle(env)
    assert env.bread_in_pot() and env.pot_on_plate() and not env._check_success()

    # switched off: success; the bread beside the pot instead: not
    env.sim.data.set_joint_qpos(env.knob_joint, 0.0)
    env.sim.forward()
    _settle(env)
    assert env._check_success()
    _put(env, env.bread, plate + np.array([0.12, 0.12, 0.03]))
    _settle(env)
    assert not env.bread_in_pot() and not env._check_success()


def test_expert_solves_seed_0_in_id(kitchen):
    task, env = kitchen
    record = run_expert(env, task, 0, "id")
    assert record.success and record.steps_to_success is not None
    assert env.cooked and env.stove_off and env.bread_in_pot() and env.pot_on_plate()
    # the sub-goals happen in the task's order
    first = {p: record.phases.index(p) for p in ("switch_on_push", "switch_off_push")}
    assert first["switch_on_push"] < first["switch_off_push"]


def test_mask_covers_task_objects(kitchen):
    task, env = kitchen
    env.afp_reset(0, "ood")
    model = env.sim.model._model
    geom, m = render_view(env, task, size=SIZE)
    assert_prefixes_marked(model, geom, m, task.relevant_prefixes, min_pixels=2, stat=np.mean, above=0.7)
    task_px = erode(np.isin(geom, geoms_with_prefixes(model, task.relevant_prefixes)))
    assert task_px.any() and m[task_px].min() > 0.5
    robot = erode(np.isin(geom, geoms_with_prefixes(model, ROBOT_PREFIXES)))
    assert robot.any() and m[robot].min() > 0.5
    distractors = erode(np.isin(geom, geoms_with_prefixes(model, (DISTRACTOR_PREFIX,))))
    assert distractors.any() and m[distractors].max() < 0.5
