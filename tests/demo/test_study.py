"""`afp study --quick` end to end: every arm's stages, the report with its table and plots, resume."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from afp.cli.main import app


@pytest.fixture(scope="module")
def quick_study(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("study") / "quick"
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, r.output


def test_quick_study_runs_every_arm_and_checkpoint(quick_study):
    out, output = quick_study
    stages = list(json.loads((out / "stages.json").read_text())["stages"])
    assert stages[:7] == ["collect_train", "collect_heldout_id", "collect_heldout_ood", "collect_masker", "masker_train",
                          "masks_predict", "masks_shuffled"]
    for arm in ("direct", "afp_gt", "shuffled", "predicted"):
        for k in (3, 6):
            assert f"train_{arm}_{k}" in stages and f"evaluate_{arm}_{k}" in stages
    assert stages.index("train_direct_6") < stages.index("train_afp_gt_3")  # direct first
    # success against step: the curve arm's earlier checkpoint is rolled out, right after its diagnosis
    i = stages.index("evaluate_afp_gt_3")
    assert stages[i + 1:i + 3] == ["curve_afp_gt_id_3", "curve_afp_gt_ood_3"] and "curve_direct_id_3" not in stages
    assert "curve_afp_gt_id_6" in stages  # --quick has no final rollouts: the last step is rolled out for the curve
    for word in ("afp_gt", "shuffled", "OOD open-loop action error", "report.html"):
        assert word in output


def test_quick_study_report_has_table_convergence_and_seeds(quick_study):
    out, _ = quick_study
    rep = json.loads((out / "report.json").read_text())
    assert [r["arm"] for r in rep["table"]] == ["direct", "afp_gt", "shuffled", "predicted"]
    assert rep["checkpoints"] == [3, 6] and rep["seeds"]["policy"] == 0 and rep["seeds"]["heldout"] == 2000
    direct, afp = rep["arms"]["direct"], rep["arms"]["afp_gt"]
    assert direct["segments"][-1]["afp"]["mode"] == "off" and afp["segments"][-1]["afp"]["mode"] == "pcgrad"
    assert [e["step"] for e in afp["evaluations"]] == [3, 6]
    curve = afp["success_curve"]
    assert set(curve) == {"id", "ood"} and [q["step"] for q in curve["id"]] == [3, 6]
    assert curve["id"][0]["episodes"] == 1 and 0 <= curve["id"][0]["wilson95"][0] <= curve["id"][0]["wilson95"][1] <= 1
    assert "success_curve" not in direct
    for e in afp["evaluations"]:
        for s in ("id", "ood"):
            ae = e["results"][s]["action_error"]
            assert ae["mean"] > 0 and ae["lo"] <= ae["mean"] <= ae["hi"]
    assert "cue_share" in afp["evaluations"][-1]["results"]["ood"]  # held-out sets carry part masks
    # the control's masks come from other episodes, recorded in its recipe
    assert rep["masks"]["shuffled"]["episode_from"] == {"0": 1, "1": 0}
    assert "soft_iou ood" in rep["contrasts"]["shuffled"] and "afp_gt" not in rep["contrasts"]
    # the predicted arm trains on the masker's store (never on the ground truth), scored against the ground truth
    store = rep["masker"]["predict"]["store"]
    assert rep["arms"]["predicted"]["segments"][-1]["masks"] == store and store.endswith("masks/predicted")
    q = rep["masker"]["predict"]["quality_vs_ground_truth"]
    cameras = len(rep["config"]["data"]["cameras"])  # scored per camera frame
    assert q["frames"] == cameras * rep["collected"]["train"]["frames"] and 0 <= q["soft_iou"]["mean"] <= 1
    # one held-out episode per setting in --quick: intervals of zero width, and no verdict claims a difference
    assert rep["verdicts"] and all("no difference shown" in v for v in rep["verdicts"])
    assert rep["stages_total_seconds"] > 0 and rep["machine"]["cpus"] >= 1
    html = (out / "report.html").read_text()
    assert len(re.findall(r"src='data:image/png;base64,", html)) == 2 and "quick run" in html
    assert "Closed-loop success against step" in html
    assert "not produced" not in html and "labelled episodes; on the fine-tuning set" in html


def test_rerun_resumes_and_another_config_is_refused(quick_study):
    out, _ = quick_study
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "done earlier" in r.output and " ...\n" not in r.output
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(out), "--set", "policy.lam=3"])
    assert r.exit_code == 2 and "--fresh" in r.output
    # --arms without the curve arm (afp_gt) is another study, not a config error about eval.curve_arms
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(out), "--arms", "direct,shuffled"])
    assert r.exit_code == 2 and "another configuration" in r.output and "curve_arms" not in r.output


def test_bad_study_options_are_named(tmp_path):
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(tmp_path / "x"), "--arms", "direct,nope"])
    assert r.exit_code == 2 and "nope" in r.output and "afp_gt" in r.output
    r = CliRunner().invoke(app, ["study", "--quick", "--out", str(tmp_path / "x"), "--set", "arms=[{name: a, masks: blurry}]"])
    assert r.exit_code == 2 and "masks" in r.output
