"""The behavioural measures' building blocks: OOD split settings, part masks, attention shares."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from afp.diagnose.run import _share
from afp.sim.scene import UnknownSettingError, check_setting, has_distractors, moves_cue
from afp.sim.tasks import get_task, ood_splits, part_prefixes


def test_settings_split_ood_into_cue_and_distractors():
    assert [moves_cue(s) for s in ("id", "ood", "ood_cue", "ood_distractors")] == [False, True, True, False]
    assert [has_distractors(s) for s in ("id", "ood", "ood_cue", "ood_distractors")] == [False, True, False, True]
    with pytest.raises(UnknownSettingError, match="ood_cue"):
        check_setting("ood_both")
    assert ood_splits(get_task("lift_cue")) == ("ood", "ood_cue", "ood_distractors")
    assert ood_splits(get_task("lift")) == ("ood",)  # no cue: the split would repeat id and ood


def test_part_prefixes_name_objects_robot_cue_and_distractors():
    parts = part_prefixes(get_task("lift_cue"))
    assert parts["objects"] == ("cube_",) and parts["cue"] == ("cue_",) and parts["distractors"] == ("distractor",)
    assert set(parts["robot"]) == {"robot0_", "gripper0_"}
    assert "cue" not in part_prefixes(get_task("lift"))


def test_attention_share_is_the_attention_mass_on_the_part():
    att = torch.tensor([[0.5, 0.25, 0.25, 0.0], [0.0, 0.0, 0.0, 0.0]])
    part = torch.tensor([[1.0, 0.5, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    s = _share(att, part)
    assert s[0] == pytest.approx(0.625) and torch.isnan(s[1])  # zero attention: no share, not 0


@pytest.fixture(scope="module")
def env():
    from afp.sim.episode import make_env

    e = make_env(get_task("lift_cue"))
    yield e
    e.close()


def _xy(env, body: str) -> np.ndarray:
    return env.sim.data._data.xpos[env.sim.model._model.body(body).id][:2].copy()


def test_ood_cue_moves_only_the_cue_and_ood_distractors_adds_only_distractors(env):
    from afp.sim.task_lift_cue import CUE_OFFSET

    env.afp_reset(3, "ood")
    cube, cue_ood, names_ood = _xy(env, "cube_main"), _xy(env, "cue_main"), env.afp_distractor_names
    env.afp_reset(3, "ood_cue")
    np.testing.assert_allclose(_xy(env, "cube_main"), cube, atol=1e-6)
    np.testing.assert_allclose(_xy(env, "cue_main"), cue_ood, atol=1e-6)  # the same moved cue as in ood
    assert env.afp_distractor_names == []
    env.afp_reset(3, "ood_distractors")
    np.testing.assert_allclose(_xy(env, "cube_main"), cube, atol=1e-6)
    np.testing.assert_allclose(_xy(env, "cue_main") - cube, CUE_OFFSET, atol=2e-3)  # the cue at its ID place
    assert env.afp_distractor_names == names_ood and len(names_ood) >= 3


def test_replay_renders_part_masks_from_the_same_segmentation(env):
    from afp.sim.episode import replay_frames, run_expert

    task = get_task("lift_cue")
    rec = run_expert(env, task, 3, "ood_distractors")
    rec.sim_states = rec.sim_states[:2]
    parts: dict = {}
    _, masks = replay_frames(env, rec, ["agentview"], 48, parts=part_prefixes(task), part_masks=parts)
    m, obj, rob = masks["agentview"], parts["objects"]["agentview"], parts["robot"]["agentview"]
    assert parts["cue"]["agentview"].max() > 0.9 and parts["distractors"]["agentview"].max() > 0.9
    assert obj.max() > 0.9 and rob.max() > 0.9
    # the relevance mask is the union of objects and robot; the cue and distractors are outside it
    assert (m + 1e-3 >= np.maximum(obj, rob)).all() and m[(obj == 0) & (rob == 0)].max() == 0
    hard_cue = parts["cue"]["agentview"] > 0.99
    assert m[hard_cue].max() < 0.5
