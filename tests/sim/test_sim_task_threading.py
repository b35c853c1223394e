"""Threading D1: the scene builds as designed, success means a real insertion, the expert threads the needle."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from sim_views import assert_prefixes_marked, render_view

from afp.sim.episode import make_env, run_expert
from afp.sim.experts import wrap
from afp.sim.task_threading import (
    MAX_OFFSET,
    MAX_WRIST_TURN,
    MIN_DEPTH,
    THREADING,
    needle_local_points,
    plan_yaws,
    ring_local_centre,
)
from afp.sim.tasks import TASKS, get_task

SIZE = 64


@pytest.fixture(scope="module")
def env():
    e = make_env(get_task("threading_d1"))
    yield e
    e.close()


def _set_needle(env, tip_end: np.ndarray, direction: np.ndarray) -> None:
    """Put the needle (kinematically) so its tip end is at ``tip_end``, pointing along ``direction``."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    yaw = np.arctan2(d[1], d[0])
    centre = tip_end - d * needle_local_points()["tip_end"][0]
    joint = env.needle.joints[0]
    env.sim.data.set_joint_qpos(joint, np.concatenate([centre, [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]]))
    env.sim.forward()


def _ring(env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pos = np.array(env.sim.data.body_xpos[env.tripod_body_id])
    rot = np.array(env.sim.data.body_xmat[env.tripod_body_id]).reshape(3, 3)
    return pos + rot @ ring_local_centre(), rot[:, 0], rot[:, 1]


def test_registered_and_imports_light():
    task = TASKS["threading_d1"]
    assert task.title == "Threading D1" and "needle" in task.instruction
    assert "yaw uniform" in task.init_distribution
    # importing the module first (before afp.sim.tasks) works and does not pull in robosuite
    code = "import sys, afp.sim.task_threading as t; assert t.TASK.name == 'threading_d1'; assert 'robosuite' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_scene_at_reset(env):
    table_z = float(env.table_offset[2])
    yaws = []
    for seed in (0, 1, 2):
        env.afp_reset(seed, "id")
        for _ in range(5):  # let everything settle on the table
            env.sim.step()
        assert not env._check_success()
        centre, axis, _ = _ring(env)
        assert centre[2] - table_z == pytest.approx(THREADING["ring_height"], abs=0.004)
        assert abs(axis[2]) < 0.02  # the ring's axis is horizontal: the needle is carried flat
        needle = np.array(env.sim.data.body_xpos[env.needle_body_id])
        assert needle[2] - table_z == pytest.approx(THREADING["handle_half"][2], abs=0.003)  # lying flat
        rot = np.array(env.sim.data.body_xmat[env.needle_body_id]).reshape(3, 3)
        yaws.append(np.arctan2(rot[1, 0], rot[0, 0]))
    assert np.ptp(yaws) > 0.1  # yaw varies from seed to seed


def test_success_needs_the_tip_through_the_hole(env):
    env.afp_reset(0, "id")
    centre, axis, side = _ring(env)
    # through the hole, centred, deep enough -> success
    _set_needle(env, centre + axis * (MIN_DEPTH + 0.005), axis)
    assert env._check_success()
    # the same from the other side of the ring (it can be threaded either way)
    _set_needle(env, centre - axis * (MIN_DEPTH + 0.005), -axis)
    assert env._check_success()
    # not deep enough
    _set_needle(env, centre + axis * (MIN_DEPTH - 0.005), axis)
    assert not env._check_success()
    # as deep, but beside the hole (through the ring's bar / outside it)
    for lateral in (MAX_OFFSET + 0.003, 0.05):
        _set_needle(env, centre + axis * (MIN_DEPTH + 0.005) + side * lateral, axis)
        assert not env._check_success(), lateral
    # pointing away: the tip is past the plane only because the handle is too
    _set_needle(env, centre + axis * 0.2, axis)
    assert not env._check_success()


def test_plan_yaws_points_the_tip_along_a_push_away_from_the_robot():
    rng = np.random.default_rng(0)
    for _ in range(200):
        needle, ring, offset = rng.uniform(-np.pi, np.pi, 3)
        current = np.pi / 2 + rng.uniform(-0.2, 0.2)
        g, turn, push = plan_yaws(needle, ring, offset, current)
        assert abs(wrap(needle + turn - push)) < 1e-9  # after the turn the tip points along the push
        assert min(abs(wrap(push - ring)), abs(wrap(push - ring - np.pi))) < 1e-9  # along the ring's axis
        assert np.cos(push) > -0.2  # never towards the robot's base
        assert abs(np.cos(g + offset - needle)) < 1e-9  # the fingers close across the handle
        assert abs(g - current) <= MAX_WRIST_TURN and abs(turn) <= MAX_WRIST_TURN  # each split in two phases


def test_expert_threads_seed_0(env):
    task = get_task("threading_d1")
    rec = run_expert(env, task, 0, "id")
    assert rec.success, rec.phases[-1]
    assert "insert" in rec.phases
    st = env.threading_state()
    assert st["depth"] >= MIN_DEPTH and st["offset"] < MAX_OFFSET


def test_mask_covers_needle_and_tripod(env):
    task = get_task("threading_d1")
    env.afp_reset(0, "id")
    model = env.sim.model._model
    geom, mask = render_view(env, task, size=SIZE)
    assert_prefixes_marked(model, geom, mask, task.relevant_prefixes, min_pixels=3, stat=np.mean, above=0.7)
    table = geom == model.geom("table_visual").id
    assert table.any() and mask[table].mean() < 0.2
