"""`afp demo --quick` end to end (the README's main job, at CI size), its report, resume and bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from afp.cli.main import app
from afp.demo.config import demo_config
from afp.demo.report import verdicts


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("demo") / "quick"
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out, r.output


def test_quick_demo_runs_every_stage_and_prints_the_headline(quick_demo):
    out, output = quick_demo
    stages = json.loads((out / "stages.json").read_text())["stages"]
    assert list(stages) == ["collect_masker", "collect_train", "collect_heldout_id", "collect_heldout_ood",
                            "collect_heldout_ood_cue", "collect_heldout_ood_distractors", "masker_train",
                            "masks_predict", "finetune_direct", "finetune_afp", "diagnose",
                            "eval_direct_id", "eval_direct_ood", "eval_afp_id", "eval_afp_ood"]
    assert all(s["seconds"] > 0 for s in stages.values())
    for word in ("direct", "afp", "Soft-IoU", "success", "report.html"):
        assert word in output


def test_quick_demo_report_holds_the_numbers_and_inline_pictures(quick_demo):
    out, _ = quick_demo
    report = json.loads((out / "report.json").read_text())
    assert [r["policy"] for r in report["headline"]] == ["direct", "afp"]
    for p in ("direct", "afp"):
        for s in ("id", "ood"):
            e = report["eval"][p][s]
            assert e["episodes"] == 1 and e["seed"] == 1000 and 0 <= e["wilson95"][0] <= e["wilson95"][1] <= 1
            d = report["diagnose"]["results"][p][s]
            assert d["soft_iou"]["n"] > 0 and 0 <= d["soft_iou"]["mean"] <= 1 and d["emd"]["mean"] >= 0
    diag = report["diagnose"]
    for p in ("direct", "afp"):
        for s in ("id", "ood", "ood_cue", "ood_distractors"):
            d = diag["results"][p][s]
            assert d["action_error"]["mean"] > 0 and d["episodes"] == 1 and {"cue_share", "object_soft_iou"} <= set(d)
        assert diag["gaps"][p]["ood_cue"]["action_error"]["pairs"] == 1  # the same scene seed in both settings
    assert diag["results"]["direct"]["id"]["distractor_share"]["mean"] == 0  # nothing to look at in ID
    assert diag["results"]["direct"]["ood_distractors"]["distractor_area"]["mean"] > 0
    assert {"action_error", "cue_share", "success"} <= {c["measure"] for c in report["contrasts"]}
    assert len(report["splits"]) == 8 and any(v.startswith("Open-loop action error") for v in report["verdicts"])
    afp_run, direct_run = report["finetune"]["afp"], report["finetune"]["direct"]
    assert 0 <= afp_run["projection_rate"] <= 1 and direct_run["projection_rate"] is None
    assert "afp_loss" in direct_run["last"]  # measured (monitor) in the direct run, for the curves
    q = report["masker"]["predict"]["quality_vs_ground_truth"]
    assert q["frames"] > 0 and 0 <= q["soft_iou"]["mean"] <= 1
    assert report["masks_used"].endswith("masks_predicted")
    html = (out / "report.html").read_text()
    assert len(re.findall(r"src='data:image/png;base64,", html)) >= 9  # scenes, masks, overlays, curves, measures, strips
    assert "not produced" not in html and "quick run" in html
    assert "src='http" not in html and "src='file" not in html  # self-contained


def test_rerun_resumes_every_finished_stage(quick_demo):
    out, _ = quick_demo
    before = json.loads((out / "stages.json").read_text())
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output.count("done earlier") == 15 and " ...\n" not in r.output  # no stage started again
    assert json.loads((out / "stages.json").read_text()) == before


def test_another_config_in_the_same_folder_is_refused(quick_demo):
    out, _ = quick_demo
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out), "--set", "policy.lam=3"])
    assert r.exit_code == 2 and "another configuration" in r.output and "--fresh" in r.output


def test_bad_options_are_named(tmp_path):
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(tmp_path / "x"), "--masks", "sam"])
    assert r.exit_code == 2 and "--masks" in r.output
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(tmp_path / "x"), "--set", "policy.stepz=3"])
    assert r.exit_code == 2 and "stepz" in r.output


def test_verdicts_follow_the_intervals():
    """The report's sentences are decided by the numbers: intervals that include 0 never claim a difference."""
    def ev(successes):
        return {"successes": sum(successes), "episodes": len(successes), "success_rate": sum(successes) / len(successes),
                "wilson95": [0.0, 1.0], "rollouts": [{"seed": 1000 + i, "success": ok} for i, ok in enumerate(successes)]}

    def ci(m, lo, hi, per=None):
        return {"mean": m, "lo": lo, "hi": hi, "n": 10, "per_episode": per or {}}

    eps = [str(2000 + i) for i in range(6)]
    same = {e: 0.1 for e in eps}
    result = {
        "diagnose": {"results": {
            "afp": {"id": {"soft_iou": ci(0.5, 0.45, 0.55), "action_error": ci(0.1, 0.1, 0.1, same)},
                    "ood": {"soft_iou": ci(0.30, 0.2, 0.4), "action_error": ci(0.1, 0.1, 0.1, same)}},
            "direct": {"id": {"soft_iou": ci(0.2, 0.15, 0.25), "action_error": ci(0.1, 0.1, 0.1, same)},
                       "ood": {"soft_iou": ci(0.33, 0.25, 0.41),
                               "action_error": ci(0.3, 0.2, 0.4, {e: 0.2 + 0.04 * k for k, e in enumerate(eps)})}}},
            "gaps": {}},
        "eval": {"afp": {"id": ev([True] * 9 + [False]), "ood": ev([True] * 8 + [False] * 2)},
                 "direct": {"id": ev([True] * 9 + [False]), "ood": ev([True] + [False] * 9)}},
    }  # fmt: skip
    v = verdicts(result)
    assert "higher" in v[0] and "do not overlap" in v[0]
    assert "lower" in v[1] and "overlap, so this sample does not separate" in v[1]
    ae = [x for x in v if x.startswith("Open-loop action error")]
    assert "includes 0" in ae[0] and "AFP's error is lower" in ae[1]  # ID identical; OOD direct is worse on every episode
    gap = next(x for x in v if x.startswith("Does AFP lose less under ood"))
    assert "AFP's gap is smaller" in gap
    succ = [x for x in v if x.startswith("Success")]
    assert "includes 0" in succ[0] and "excludes 0" in succ[1] and "McNemar p = 0.016" in succ[1]  # 7 discordant pairs
    assert not any("Neither policy" in x for x in v)


def test_presets_differ_only_in_size_and_hash_differently():
    full, quick = demo_config(), demo_config(quick=True)
    assert full.preset == "full" and quick.preset == "quick"
    assert quick.policy.steps < full.policy.steps and quick.data.train_episodes < full.data.train_episodes
    assert quick.policy.lam == full.policy.lam and quick.data.task == full.data.task
    assert full.fingerprint() != quick.fingerprint() == demo_config(quick=True).fingerprint()


def test_rollout_strips_show_a_success_and_a_failure_when_there_are_both(tmp_path):
    from afp.demo.figures import rollout_strips

    rolls = [{"episode": i, "seed": 10 + i, "success": i in (2, 3), "steps": 5, "strip": f"s{i}.png"} for i in range(4)]
    picked = rollout_strips({"rollouts": rolls, "out": str(tmp_path)}, 3)
    assert [p.name for _, p in picked] == ["s2.png", "s0.png", "s1.png"]
    assert picked[0][0].startswith("seed 12: success") and "fail" in picked[1][0]
