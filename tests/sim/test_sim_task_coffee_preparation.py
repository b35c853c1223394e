"""Coffee Preparation D1: the scene, its success check, the expert and the masks."""

from __future__ import annotations

import numpy as np
import pytest
from sim_views import assert_prefixes_marked, render_view

from afp.sim.envs import COFFEE
from afp.sim.episode import make_env, run_expert
from afp.sim.experts import Sim
from afp.sim.masks import geom_relevance_lut, geoms_with_prefixes
from afp.sim.props_drawer_mug import DRAWER, drawer_opening, point_in_drawer
from afp.sim.scene import DISTRACTOR_PREFIX
from afp.sim.tasks import get_task

TASK = "coffee_preparation_d1"


@pytest.fixture(scope="module")
def env():
    e = make_env(get_task(TASK))
    yield e
    e.close()


def _set_free(env, obj, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    env.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.asarray(pos, float), quat]))


def test_registered():
    task = get_task(TASK)
    assert task.title == "Coffee Preparation D1"
    assert {"coffee_machine_", "cabinet_", "mug_", "pod_"} <= set(task.relevant_prefixes)
    assert "yaw uniform" in task.init_distribution


def test_reset_pod_in_closed_drawer_lid_open_not_success(env):
    for seed in (0, 1):
        env.afp_reset(seed, "id")
        for _ in range(5):  # let the pod settle on the drawer floor
            env.step(np.zeros(7))
        sim = Sim(env)
        assert drawer_opening(sim) < 0.005
        assert env.lid_angle > 1.0
        local = point_in_drawer(sim, sim.body_pos("pod_main"))
        assert abs(local[0]) < DRAWER["interior_half_x"] and 0.0 < local[2] < COFFEE["pod"][1] + 0.01
        assert not env._check_success() and not env.mug_on_tray() and not env.pod_in_holder()


def test_success_needs_mug_pod_and_lid(env):
    env.afp_reset(0, "id")
    holder = env.sim.data.body_xpos[env.machine_body_id].copy()
    h = COFFEE["holder"]
    _set_free(env, env.pod, holder + [0, 0, -(h["floor_half_height"] + h["wall_half_height"]) + 2 * h["floor_half_height"] + COFFEE["pod"][1]])
    _set_free(env, env.mug, env.tray_centre() + [0, 0, env.mug_variant.half_height + 0.001])
    env.sim.data.set_joint_qpos(env.lid_joint, 0.0)
    env.sim.forward()
    assert env.mug_on_tray() and env.pod_in_holder() and env._check_success()
    env.sim.data.set_joint_qpos(env.lid_joint, 0.5)  # lid not shut
    env.sim.forward()
    assert not env._check_success()
    env.sim.data.set_joint_qpos(env.lid_joint, 0.0)
    lying = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # a quarter turn about x
    _set_free(env, env.mug, env.tray_centre() + [0, 0, env.mug_variant.radius + 0.001], lying)
    env.sim.forward()
    assert not env.mug_on_tray() and not env._check_success()


def test_expert_solves_seed_0_in_id(env):
    rec = run_expert(env, get_task(TASK), 0, "id")
    assert rec.success, rec.phases[-1]
    assert "pull" in rec.phases and "lid_push" in rec.phases


def test_mask_covers_the_task_objects(env):
    task = get_task(TASK)
    env.afp_reset(0, "ood")
    model = env.sim.model._model
    geom, mask = render_view(env, task)
    assert_prefixes_marked(model, geom, mask, ("coffee_machine_", "cabinet_housing", "mug_"), min_pixels=5,
                           stat=np.median, above=0.9)
    pod = geoms_with_prefixes(model, ("pod_",))
    lut = geom_relevance_lut(model, task.mask_prefixes)
    assert len(pod) and lut[pod + 1].min() == 1.0  # hidden in the closed drawer at reset, relevant all the same
    distractors = np.isin(geom, geoms_with_prefixes(model, (DISTRACTOR_PREFIX,)))
    assert distractors.any() and np.median(mask[distractors]) < 0.1
