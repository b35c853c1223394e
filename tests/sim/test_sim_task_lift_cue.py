"""Lift with a shortcut cue: the cue sits at its fixed offset in ID, elsewhere in OOD, and is never relevant."""

from __future__ import annotations

import numpy as np
import pytest
from sim_views import render_view

from afp.sim.episode import make_env, run_expert
from afp.sim.masks import geoms_with_prefixes
from afp.sim.task_lift_cue import CUE_MIN_DISTANCE_OOD, CUE_OFFSET, cue_position
from afp.sim.tasks import get_task


@pytest.fixture(scope="module")
def env():
    e = make_env(get_task("lift_cue"))
    yield e
    e.close()


def _xy(env, body: str) -> np.ndarray:
    return env.sim.data._data.xpos[env.sim.model._model.body(body).id][:2].copy()


def test_id_cue_keeps_its_offset_and_ood_moves_it(env):
    for seed in (0, 1, 2):
        env.afp_reset(seed, "id")
        cube, cue = _xy(env, "cube_main"), _xy(env, "cue_main")
        np.testing.assert_allclose(cue - cube, CUE_OFFSET, atol=2e-3)
        env.afp_reset(seed, "ood")
        np.testing.assert_allclose(_xy(env, "cube_main"), cube, atol=1e-6)  # same layout in both settings
        cue_ood = _xy(env, "cue_main")
        assert np.linalg.norm(cue_ood - cube) >= CUE_MIN_DISTANCE_OOD - 2e-3
        assert np.linalg.norm(cue_ood - (cube + CUE_OFFSET)) >= CUE_MIN_DISTANCE_OOD - 2e-3
        assert len(env.afp_distractor_names) >= 3


def test_ood_cue_positions_are_seeded():
    a = cue_position("ood", 7, np.zeros(2), np.zeros(2))
    np.testing.assert_array_equal(a, cue_position("ood", 7, np.zeros(2), np.zeros(2)))
    assert not np.allclose(a, cue_position("ood", 8, np.zeros(2), np.zeros(2)))


def test_cue_is_visible_but_not_relevant(env):
    task = get_task("lift_cue")
    env.afp_reset(0, "id")
    model = env.sim.model._model
    geom, m = render_view(env, task, soft=False)
    cue = np.isin(geom, geoms_with_prefixes(model, ("cue_",)))
    cube = np.isin(geom, geoms_with_prefixes(model, ("cube_",)))
    assert cue.sum() > cube.sum() > 4  # the cue is the bigger, easier target
    assert m[cue].max() == 0.0 and m[cube].min() == 1.0


def test_expert_lifts_the_cube_despite_the_cue(env):
    task = get_task("lift_cue")
    assert run_expert(env, task, 0, "id").success
    assert run_expert(env, task, 0, "ood").success


def test_reach_cue_expert_touches_the_cube_and_success_needs_the_cube():
    """reach_cue: the same scenes; the expert's open gripper ends on the cube. Its success is about the cube:
    the grip point held where the cue says the cube is (the ID offset, in an OOD scene) is not a success."""
    from afp.sim.experts import Sim
    from afp.sim.task_lift_cue import REACH_TOLERANCE

    task = get_task("reach_cue")
    env = make_env(task)
    try:
        for setting in ("id", "ood"):
            rec = run_expert(env, task, 1, setting)
            assert rec.success and rec.steps_to_success is not None and rec.steps_to_success < task.horizon
            assert "descend" in rec.phases and "grasp" not in rec.phases
        env.afp_reset(1, "ood")
        sim = Sim(env)
        cue, cube = sim.body_pos("cue_main"), sim.body_pos("cube_main")
        fake = cue - np.array([*CUE_OFFSET, 0.0])  # where the shortcut points in this OOD scene
        assert np.linalg.norm(fake - cube) > 3 * REACH_TOLERANCE
        assert not env._check_success()  # the start pose is no success either
    finally:
        env.close()


def test_every_task_on_the_cue_scenes_measures_its_cue_and_splits_its_ood():
    # reach_cue shares lift_cue's scenes (the cue moves in OOD) but was missing from SHORTCUT_CUES: its
    # diagnosis had no cue share and no ood_cue / ood_distractors split.
    from afp.sim.tasks import get_task, ood_splits, part_prefixes

    for name in ("lift_cue", "reach_cue"):
        task = get_task(name)
        assert ood_splits(task) == ("ood", "ood_cue", "ood_distractors")
        assert part_prefixes(task)["cue"] == ("cue_",)
