"""Mug Cleanup O2: the scene, its success check, the O2 mug variation, the expert and the masks."""

from __future__ import annotations

import numpy as np
import pytest
from sim_views import assert_prefixes_marked, render_view

from afp.sim.episode import make_env, run_expert
from afp.sim.experts import Sim
from afp.sim.masks import geoms_with_prefixes
from afp.sim.props_drawer_mug import CABINET, DRAWER, MUG_VARIANTS, drawer_opening, mug_variant_for_seed
from afp.sim.scene import DISTRACTOR_PREFIX
from afp.sim.tasks import get_task

TASK = "mug_cleanup_o2"


@pytest.fixture(scope="module")
def env():
    e = make_env(get_task(TASK))
    yield e
    e.close()


def _mug_geom_radius(env) -> float:
    m = env.sim.model._model
    mug = env.mug_body_id
    return max(float(m.geom_size[g, 0]) for g in range(m.ngeom) if int(m.geom_bodyid[g]) == mug and m.geom_type[g] == 5)


def test_registered_with_its_distribution():
    task = get_task(TASK)
    assert task.title == "Mug Cleanup O2"
    assert "cabinet_" in task.relevant_prefixes and "mug_" in task.relevant_prefixes
    assert "O2" in task.init_distribution and "yaw uniform" in task.init_distribution


def test_reset_is_not_a_success_and_the_drawer_starts_closed(env):
    for seed in (0, 1):
        env.afp_reset(seed, "id")
        sim = Sim(env)
        assert drawer_opening(sim) == pytest.approx(0.0, abs=1e-6)
        assert not env._check_success()
        assert not env.mug_in_drawer()
        # the mug stands on the table, away from the cabinet
        assert np.linalg.norm(sim.body_pos("mug_root")[:2] - sim.body_pos("cabinet_root")[:2]) > 0.2


def test_o2_the_seed_picks_the_mug_and_the_model_follows(env):
    picks = {mug_variant_for_seed(s) for s in range(40)}
    assert len(picks) >= 4  # the variation is real, not one mug
    seen = {}
    for seed in range(8):
        env.afp_reset(seed, "id")
        want = MUG_VARIANTS[mug_variant_for_seed(seed)]
        assert env.mug_variant == want
        seen[want.name] = _mug_geom_radius(env)
        assert seen[want.name] == pytest.approx(want.radius)
    assert len(seen) >= 2
    # same seed, same mug and layout
    env.afp_reset(3, "id")
    a = Sim(env).body_pos("mug_root")
    env.afp_reset(5, "id")
    env.afp_reset(3, "id")
    np.testing.assert_allclose(Sim(env).body_pos("mug_root"), a)


def test_success_needs_mug_inside_drawer_closed(env):
    env.afp_reset(0, "id")
    sim = Sim(env)
    v = env.mug_variant
    cab = sim.body_pos("cabinet_root")
    inside = cab + np.array([0.0, DRAWER["drawer_y"], DRAWER["floor_top"] + v.half_height + 0.002])
    joint = env.mug.joints[0]
    env.sim.data.set_joint_qpos(joint, np.concatenate([inside, [1.0, 0, 0, 0]]))
    env.sim.forward()
    assert env.mug_in_drawer() and env._check_success()
    env.sim.data.set_joint_qpos(env.drawer_joint, 0.5 * CABINET["open"])  # the drawer (and the mug) slid out
    env.sim.data.set_joint_qpos(joint, np.concatenate([inside + [0, 0.5 * CABINET["open"], 0], [1.0, 0, 0, 0]]))
    env.sim.forward()
    assert env.mug_in_drawer() and not env._check_success()
    env.sim.data.set_joint_qpos(env.drawer_joint, 0.0)
    env.sim.data.set_joint_qpos(joint, np.concatenate([cab + [-0.25, 0.1, 0.0], [1.0, 0, 0, 0]]))  # on the table
    env.sim.forward()
    assert not env.mug_in_drawer() and not env._check_success()


def test_expert_solves_seed_0_in_id(env):
    rec = run_expert(env, get_task(TASK), 0, "id")
    assert rec.success, rec.phases[-1]
    assert drawer_opening(Sim(env)) < CABINET["closed_below"]
    assert "pull" in rec.phases and "push" in rec.phases


def test_mask_covers_cabinet_and_mug_not_distractors(env):
    task = get_task(TASK)
    env.afp_reset(0, "ood")
    model = env.sim.model._model
    geom, mask = render_view(env, task)
    assert_prefixes_marked(model, geom, mask, ("cabinet_housing", "cabinet_drawer", "mug_"), min_pixels=5,
                           stat=np.median, above=0.9)
    distractors = np.isin(geom, geoms_with_prefixes(model, (DISTRACTOR_PREFIX,)))
    assert distractors.any() and np.median(mask[distractors]) < 0.1
    # the drawer's keep-out box is never drawn
    assert not np.isin(geom, geoms_with_prefixes(model, ("cabinet_sweep",))).any()
