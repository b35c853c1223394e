"""Scenes are a function of the seed: same seed, same scene; different seeds, different distractors."""

from __future__ import annotations

import numpy as np
import pytest

from afp.diagnose.stats import wilson_interval
from afp.sim.episode import make_env
from afp.sim.render import SceneRenderer
from afp.sim.scene import DISTRACTOR_CLASSES, check_setting, plan_distractors
from afp.sim.tasks import get_task


@pytest.fixture(scope="module")
def env():
    e = make_env(get_task("lift"))
    yield e
    e.close()


def _scene(env, seed, setting):
    env.afp_reset(seed, setting)
    d = env.sim.data
    cube = d.body_xpos[env.sim.model.body_name2id("cube_main")].copy()
    r = SceneRenderer(env.sim.model._model, 48, 48)
    img = r.render(env.sim.data._data, "agentview", segmentation=False).rgb
    r.close()
    return cube, d.qpos.copy(), list(env.afp_distractor_classes), img


def test_same_seed_same_scene(env):
    a = _scene(env, 11, "ood")
    _scene(env, 12, "ood")  # something else in between
    b = _scene(env, 11, "ood")
    np.testing.assert_allclose(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1])
    assert a[2] == b[2] and 3 <= len(a[2]) <= 5
    np.testing.assert_array_equal(a[3], b[3])


def test_different_seeds_different_distractors(env):
    plans = {tuple((s.cls, s.rgba) for s in plan_distractors(seed).items) for seed in range(6)}
    assert len(plans) == 6
    a, b = _scene(env, 21, "ood"), _scene(env, 22, "ood")
    assert a[2] != b[2] or not np.allclose(a[1][-7 * len(a[2]) :], b[1][-7 * len(b[2]) :])
    assert not np.array_equal(a[3], b[3])


def test_id_and_ood_share_the_task_layout(env):
    cube_id, qpos_id, classes_id, _ = _scene(env, 5, "id")
    cube_ood, _, classes_ood, _ = _scene(env, 5, "ood")
    assert classes_id == [] and len(classes_ood) >= 3
    np.testing.assert_allclose(cube_id[:2], cube_ood[:2], atol=1e-6)
    cube_id2, qpos_id2, _, _ = _scene(env, 5, "id")  # back to ID: the distractors are gone again
    np.testing.assert_allclose(qpos_id, qpos_id2)


def test_layout_does_not_depend_on_what_ran_before():
    """A fresh env's first ID reset (no model rebuild) and ID/OOD resets after rebuilds share the layout."""
    fresh = make_env(get_task("lift"))
    try:
        first = _scene(fresh, 5, "id")[0]
        after_ood = [_scene(fresh, 5, s)[0] for s in ("ood", "id")]
        _scene(fresh, 9, "ood")
        later = _scene(fresh, 5, "id")[0]
    finally:
        fresh.close()
    for other in (*after_ood, later):
        np.testing.assert_allclose(first[:2], other[:2], atol=1e-6)


def test_distractors_keep_clear_of_task_objects_and_gripper(env):
    for seed in range(3):
        env.afp_reset(seed, "ood")
        d, m = env.sim.data, env.sim.model
        cube = d.body_xpos[m.body_name2id("cube_main")][:2]
        eef = d.site_xpos[env.robots[0].eef_site_id["right"]][:2]
        for obj in env._afp_distractors:
            p = d.body_xpos[m.body_name2id(obj.root_body)][:2]
            assert np.linalg.norm(p - cube) > obj.horizontal_radius
            assert np.linalg.norm(p - eef) > 0.10


def test_plans_respect_exclusions_and_counts():
    for seed in range(20):
        plan = plan_distractors(seed, exclude=("SquareNutObject", "RoundNutObject"))
        assert 3 <= len(plan.items) <= 5
        assert all(s.cls in DISTRACTOR_CLASSES and "Nut" not in s.cls for s in plan.items)
    with pytest.raises(ValueError, match="setting"):
        check_setting("test")


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = wilson_interval(10, 10)
    assert abs(lo - 0.7225) < 1e-3 and hi == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 0)


def test_unknown_gl_backend_is_named(monkeypatch):
    from afp.sim.backend import RenderingUnavailableError, select_gl_backend

    monkeypatch.setenv("MUJOCO_GL", "wgl")
    with pytest.raises(RenderingUnavailableError, match="libosmesa6"):
        select_gl_backend()
