"""Several training seeds in ``afp demo``: the t-interval, the across-seed table, its verdicts, presets and layout.

No simulator or training here (the end-to-end several-seed run is in test_demo.py)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from afp.demo.config import demo_config
from afp.demo.pipeline import DemoPaths, stage_names
from afp.demo.seeds import across_seeds, seed_rows, seed_verdicts, seeds_figure, t_interval
from afp.errors import UserError


def test_t_interval_matches_a_hand_computation():
    # 0.2, 0.4, 0.6: mean 0.4, sd 0.2, se 0.2 / sqrt(3) = 0.115470; t(0.975, 2 df) = 4.302653
    d = t_interval([0.2, 0.4, 0.6])
    assert d["n"] == 3 and d["mean"] == pytest.approx(0.4)
    assert d["t"] == pytest.approx(4.302653, abs=1e-6) and d["sd"] == pytest.approx(0.2)
    assert d["lo"] == pytest.approx(0.4 - 0.496827, abs=1e-6) and d["hi"] == pytest.approx(0.4 + 0.496827, abs=1e-6)
    two = t_interval([1.0, 2.0])  # t(0.975, 1 df) = 12.7062; sd 0.7071, se 0.5
    assert two["hi"] - two["mean"] == pytest.approx(12.7062 * 0.5, abs=1e-3)
    one = t_interval([0.3, None, float("nan")])  # one finite value: a point, and no t
    assert one["n"] == 1 and one["n_excluded"] == 2 and one["lo"] == one["hi"] == 0.3 and math.isnan(one["t"])


def _ci(m: float) -> dict:
    return {"mean": m, "lo": m, "hi": m, "n": 8, "per_episode": {}}


def _run(iou_direct: float, iou_afp: float, success: dict[str, list[bool]]) -> dict:
    def diag(iou: float) -> dict:
        return {s: {"soft_iou": _ci(iou), "emd": _ci(1 - iou), "action_error": _ci(0.1)} for s in ("id", "ood")}

    def ev(oks: list[bool]) -> dict:
        return {"id": {"success_rate": sum(oks) / len(oks), "successes": sum(oks), "episodes": len(oks),
                       "rollouts": [{"seed": 1000 + i, "success": ok} for i, ok in enumerate(oks)]}}

    return {"diagnose": {"results": {"direct": diag(iou_direct), "afp": diag(iou_afp)},
                         "gaps": {p: {"ood": {"action_error": _ci(0.05)}} for p in ("direct", "afp")}},
            "eval": {p: ev(success[p]) for p in ("direct", "afp")}}


def test_across_seed_section_holds_per_seed_values_means_and_pooled_success():
    per_seed = {"0": _run(0.2, 0.5, {"direct": [False, False], "afp": [True, False]}),
                "1": _run(0.25, 0.55, {"direct": [False, True], "afp": [True, True]}),
                "2": _run(0.15, 0.6, {"direct": [False, False], "afp": [True, False]})}
    sec = across_seeds(per_seed, ["id"])
    assert sec["training_seeds"] == [0, 1, 2] and sec["n"] == 3
    iou = sec["measures"]["Soft-IoU ID"]
    assert iou["direct"]["per_seed"] == {"0": 0.2, "1": 0.25, "2": 0.15}
    assert iou["afp"]["mean"] == pytest.approx(0.55) and iou["afp"]["t"] == pytest.approx(4.302653, abs=1e-6)
    assert iou["afp_minus_direct"]["per_seed"]["2"] == pytest.approx(0.45)
    assert "cue share ID" not in sec["measures"]  # no seed measured it: no row
    assert sec["measures"]["success ID"]["afp"]["per_seed"] == {"0": 0.5, "1": 1.0, "2": 0.5}
    pooled = sec["success_pooled"]["id"]
    assert pooled["pairs"] == 6 and pooled["afp"] == {"successes": 4, "rollouts": 6}
    assert (pooled["only_a"], pooled["only_b"], pooled["both"]) == (0, 3, 1)  # discordant pairs over all seeds
    assert pooled["mcnemar_p"] == pytest.approx(0.25)
    rows = seed_rows(sec)
    assert rows[0] == {"measure": "Soft-IoU ID", "policy": "direct", "seed 0": "0.200", "seed 1": "0.250",
                       "seed 2": "0.150", "mean [95% t over seeds]": "0.200 [0.076, 0.324]"}


def test_seeds_figure_draws_a_panel_per_measure(tmp_path: Path):
    import numpy as np
    from PIL import Image

    per_seed = {"0": _run(0.2, 0.5, {"direct": [False, False], "afp": [True, False]}),
                "1": _run(0.25, 0.55, {"direct": [False, True], "afp": [True, True]})}
    per_seed["1"]["diagnose"]["results"]["afp"]["id"].pop("soft_iou")  # a measure one seed could not score
    png = seeds_figure(across_seeds(per_seed, ["id"]), tmp_path / "figs" / "seeds.png")
    img = np.asarray(Image.open(png).convert("L"))
    assert img.shape[1] > img.shape[0] > 200 and img.std() > 10  # drawn, not blank


def test_seed_verdicts_claim_only_what_the_intervals_separate():
    per_seed = {str(k): _run(0.2 + 0.01 * k, 0.5 + 0.01 * k, {"direct": [False], "afp": [False]}) for k in range(3)}
    per_seed["1"]["diagnose"]["results"]["afp"]["ood"]["soft_iou"] = _ci(0.05)  # AFP's OOD spread now covers direct's
    v = seed_verdicts(across_seeds(per_seed, ["id"]))
    iou_id = next(x for x in v if x.startswith("Soft-IoU ID"))
    iou_ood = next(x for x in v if x.startswith("Soft-IoU OOD"))
    assert "AFP's is higher; the intervals do not overlap" in iou_id
    assert "no difference resolved (the intervals overlap)" in iou_ood
    assert any(x.startswith("Success, ID, pooled over 3") and "no difference resolved" in x for x in v)
    assert v[-1].startswith("Neither policy solved any rollout")
    two = {k: per_seed[k] for k in ("0", "2")}  # two seeds: an interval, but no claim
    assert "fewer than 3 seeds" in next(x for x in seed_verdicts(across_seeds(two, ["id"])) if x.startswith("Soft-IoU ID"))


def test_a_difference_every_seed_shows_is_named_even_when_the_intervals_overlap():
    # Direct's Soft-IoU spreads widely between seeds; AFP is 0.09-0.11 above it in each: paired, that is resolved.
    per_seed = {str(k): _run(d, d + g, {"direct": [False], "afp": [False]})
                for k, (d, g) in enumerate([(0.2, 0.10), (0.5, 0.11), (0.8, 0.09)])}
    v = seed_verdicts(across_seeds(per_seed, ["id"]))
    iou_id = next(x for x in v if x.startswith("Soft-IoU ID"))
    assert "the two intervals overlap, but paired seed by seed AFP minus direct is 0.100 [0.075, 0.125]" in iou_id
    assert "(AFP higher in 3 of 3 seeds)" in iou_id


def test_long_preset_and_seeds_leave_the_other_presets_alone():
    long, full, quick = demo_config(preset="long"), demo_config(), demo_config(quick=True)
    assert long.preset == "long" and long.policy.training_seeds() == [0, 1, 2]
    assert (long.policy.steps, long.eval.episodes) == (full.policy.steps, 30)
    assert long.data == full.data and long.masker == full.masker and long.policy.lam == full.policy.lam
    assert full.policy.training_seeds() == [0] and full.policy.seeds is None
    assert "seeds" not in full.model_dump(mode="json")["policy"]  # unset: old configs keep their fingerprints
    assert "policy_overrides" not in full.model_dump(mode="json")["eval"]  # likewise while empty
    replan = demo_config(overrides={"eval": {"policy_overrides": {"n_action_steps": 1}}})
    assert replan.eval.policy_overrides == {"n_action_steps": 1} and replan.fingerprint() != full.fingerprint()
    assert demo_config(quick=True, overrides={"policy": {"seeds": [0, 1]}}).fingerprint() != quick.fingerprint()
    assert demo_config(preset="quick") == quick
    with pytest.raises(UserError, match="contradict"):
        demo_config(quick=True, preset="long")
    with pytest.raises(UserError, match="known: full, quick, long"):
        demo_config(preset="huge")
    with pytest.raises(ValueError, match="distinct"):
        demo_config(overrides={"policy": {"seeds": [1, 1]}})


def test_several_seeds_get_their_own_stages_and_folders_data_is_shared(tmp_path: Path):
    one = stage_names(demo_config(quick=True, overrides={"masks": "gt"}))
    assert "finetune_direct" in one and not any("_s0" in n for n in one)
    names = stage_names(demo_config(quick=True, overrides={"policy": {"seeds": [0, 1]}}))
    assert [n for n in names if n.startswith(("collect", "mask"))] == [
        "collect_masker", "collect_train", "collect_heldout_id", "collect_heldout_ood", "collect_heldout_ood_cue",
        "collect_heldout_ood_distractors", "masker_train", "masks_predict"]
    assert names[8:15] == ["finetune_direct_s0", "finetune_afp_s0", "diagnose_s0", "eval_direct_id_s0",
                           "eval_direct_ood_s0", "eval_afp_id_s0", "eval_afp_ood_s0"]
    assert names[15:] == [n.replace("_s0", "_s1") for n in names[8:15]]
    paths = DemoPaths(tmp_path)  # the positional form the benchmarks use
    s1 = paths.for_seed(1)
    assert paths.runs["afp"] == tmp_path / "finetune" / "afp" and paths.diagnose == tmp_path / "diagnose"
    assert s1.runs["afp"] == tmp_path / "finetune" / "seed_1" / "afp" and s1.diagnose == tmp_path / "diagnose" / "seed_1"
    assert s1.evals[("direct", "ood")] == tmp_path / "eval" / "seed_1" / "direct_ood"
    assert s1.train_set == paths.train_set and s1.diag == paths.diag and s1.figures == paths.figures
