"""Ground-truth masks: relevant objects (task objects, arm, gripper) in, distractors and background out."""

from __future__ import annotations

import numpy as np
import pytest
from sim_views import erode

from afp.sim.episode import make_env
from afp.sim.masks import ROBOT_PREFIXES, geom_relevance_lut, geoms_with_prefixes, hard_mask, soft_mask
from afp.sim.render import SceneRenderer
from afp.sim.scene import DISTRACTOR_PREFIX
from afp.sim.tasks import get_task

SIZE = 64


@pytest.fixture(scope="module")
def ood_scene():
    task = get_task("stack")
    env = make_env(task)
    env.afp_reset(3, "ood")
    model = env.sim.model._model
    renderer = SceneRenderer(model, SIZE, SIZE)
    frames = {c: renderer.render(env.sim.data._data, c) for c in ("agentview", "robot0_eye_in_hand")}
    renderer.close()
    yield task, env, model, frames
    env.close()


def test_lut_matches_a_per_pixel_reference(ood_scene):
    task, env, model, frames = ood_scene
    lut = geom_relevance_lut(model, task.mask_prefixes)
    geom = frames["agentview"].geom
    names = [model.body(int(model.geom_bodyid[g])).name if g >= 0 else "" for g in range(-1, model.ngeom)]
    ref = np.array([[1.0 if names[g + 1].startswith(task.mask_prefixes) else 0.0 for g in row] for row in geom], np.float32)
    np.testing.assert_array_equal(hard_mask(geom, lut), ref)


def test_relevant_in_distractors_out(ood_scene):
    task, env, model, frames = ood_scene
    lut = geom_relevance_lut(model, task.mask_prefixes)
    cubes = geoms_with_prefixes(model, task.relevant_prefixes)
    robot = geoms_with_prefixes(model, ROBOT_PREFIXES)
    distractors = geoms_with_prefixes(model, (DISTRACTOR_PREFIX,))
    assert len(distractors) > 0 and len(cubes) > 0
    seen_distractor = False
    for cam, f in frames.items():
        m = soft_mask(f.geom, lut)
        assert m.dtype == np.float32 and m.shape == (SIZE, SIZE)
        assert 0.0 <= m.min() and m.max() <= 1.0
        for ids, relevant in ((cubes, True), (robot, True), (distractors, False)):
            inside = erode(np.isin(f.geom, ids))
            if not inside.any():
                continue
            if relevant:
                assert m[inside].min() > 0.5, (cam, "relevant pixels lost")
            else:
                seen_distractor = True
                assert m[inside].max() < 0.5, (cam, "distractor pixels marked relevant")
        # background (table, floor, mount) far from anything relevant is exactly 0
        far = erode(hard_mask(f.geom, lut) == 0, r=3)
        assert far.any() and m[far].max() == 0.0
    assert seen_distractor, "no distractor interior visible from any camera; pick another seed"
    # the cubes are visible from the agent view and count as relevant
    assert np.isin(frames["agentview"].geom, cubes).sum() > 4


def test_soft_edges_are_continuous(ood_scene):
    task, env, model, frames = ood_scene
    lut = geom_relevance_lut(model, task.mask_prefixes)
    m = soft_mask(frames["agentview"].geom, lut)
    between = (m > 0.05) & (m < 0.95)
    assert between.any(), "soft mask has no intermediate values"
    hard = hard_mask(frames["agentview"].geom, lut)
    assert np.abs(m - hard).mean() < 0.1  # blur only touches the edges
    np.testing.assert_array_equal(soft_mask(frames["agentview"].geom, lut, sigma=0), hard)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="relevant_prefixes"):
        geom_relevance_lut(None, ())
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        hard_mask(np.zeros((2, 2, 2), np.int32), np.zeros(3, np.float32))
