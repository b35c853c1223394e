"""`afp demo --quick` end to end (the README's main job, at CI size), its report, resume and bad input; and with two seeds."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from afp.cli.main import app
from afp.demo.config import demo_config
from afp.demo.pipeline import stage_names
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
    assert q["episodes"] == q["soft_iou"]["n"] == report["collected"]["train"]["episodes"]  # the interval's unit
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


# -- several training seeds ------------------------------------------------------------------------------
TWO_SEEDS = ["--set", "policy.seeds=[0,1]"]


@pytest.fixture(scope="module")
def two_seed_demo(quick_demo, tmp_path_factory) -> tuple[Path, str]:
    """``afp demo --quick --set policy.seeds=[0,1]``, its shared stages taken from the one-seed quick demo.

    Data and masker do not depend on the policy seed, so the one-seed run's (copied with their stage records,
    under this config's fingerprint) are what this run would make; only the per-seed stages run here, which
    keeps the added test time to the two seeds' fine-tunes, diagnoses and rollouts.
    """
    src, _ = quick_demo
    out = tmp_path_factory.mktemp("demo_seeds") / "two_seeds"
    out.mkdir()
    cfg = demo_config(quick=True, overrides={"policy": {"seeds": [0, 1]}, "masks": "predicted"})
    for folder in ("data", "masker", "masks_predicted"):
        shutil.copytree(src / folder, out / folder)
    record = json.loads((src / "stages.json").read_text().replace(str(src), str(out)))
    shared = [n for n in stage_names(cfg) if n.startswith(("collect_", "masker_", "masks_"))]
    (out / "stages.json").write_text(json.dumps({"fingerprint": cfg.fingerprint(),
                                                 "stages": {n: record["stages"][n] for n in shared}}))
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out), *TWO_SEEDS])
    assert r.exit_code == 0, r.output
    assert r.output.count("done earlier") == len(shared) == 8
    return out, r.output


def _same(a: float | None, b: float | None) -> bool:
    return (a is None and b is None) or a == b or (a is not None and b is not None and math.isnan(a) and math.isnan(b))


def _stage_value(stages: dict, label: str, seed: str, policy: str) -> float:
    """The value behind an across-seed row, read from that seed's own stage record."""
    if label.startswith("success "):
        return stages[f"eval_{policy}_{label.split()[1].lower()}_s{seed}"]["result"]["success_rate"]
    diag = stages[f"diagnose_s{seed}"]["result"]
    if label == "action error gap OOD-ID":
        return diag["gaps"][policy]["ood"]["action_error"]["mean"]
    name, setting = label.rsplit(" ", 1)
    m = {"Soft-IoU": "soft_iou", "object Soft-IoU": "object_soft_iou", "EMD": "emd", "action error": "action_error",
         "cue share": "cue_share"}[name]
    return diag["results"][policy][setting.lower()][m]["mean"]


def test_two_seeds_run_per_seed_stages_into_per_seed_folders(two_seed_demo):
    out, output = two_seed_demo
    cfg = demo_config(quick=True, overrides={"policy": {"seeds": [0, 1]}})
    stages = json.loads((out / "stages.json").read_text())["stages"]
    assert list(stages) == stage_names(cfg) and len(stages) == 8 + 2 * 7
    for k in (0, 1):
        for p in ("direct", "afp"):
            assert (out / "finetune" / f"seed_{k}" / p / "summary.json").is_file()
            assert stages[f"finetune_{p}_s{k}"]["result"]["seed"] == k
            for s in ("id", "ood"):
                assert Path(stages[f"eval_{p}_{s}_s{k}"]["result"]["out"]) == out / "eval" / f"seed_{k}" / f"{p}_{s}"
        assert (out / "diagnose" / f"seed_{k}" / "report.json").is_file()
        assert (out / "figures" / f"seed_{k}" / "curves.png").is_file()
    assert not (out / "finetune" / "direct").exists() and not (out / "diagnose" / "report.json").exists()
    assert "across training seeds" in output


def test_across_seed_section_repeats_the_per_seed_values_and_their_mean(two_seed_demo):
    out, _ = two_seed_demo
    report = json.loads((out / "report.json").read_text())
    stages = json.loads((out / "stages.json").read_text())["stages"]
    sec = report["seeds"]
    assert sec["training_seeds"] == [0, 1] and sec["n"] == 2 and list(report["per_seed"]) == ["0", "1"]
    assert set(sec["measures"]) == {f"{m} {s}" for m in ("Soft-IoU", "object Soft-IoU", "EMD", "action error", "cue share")
                                    for s in ("ID", "OOD")} | {"action error gap OOD-ID", "success ID", "success OOD"}
    for label, row in sec["measures"].items():
        for p in ("direct", "afp"):
            per = row[p]["per_seed"]
            assert all(_same(per[k], _stage_value(stages, label, k, p)) for k in ("0", "1")), (label, p)
            finite = [v for v in per.values() if v is not None and not math.isnan(v)]
            if len(finite) == 2:
                assert row[p]["mean"] == pytest.approx(sum(finite) / 2) and row[p]["t"] == pytest.approx(12.7062, abs=1e-4)
    for k in ("0", "1"):  # the per-seed headline shows the same numbers
        v = sec["measures"]["Soft-IoU ID"]["afp"]["per_seed"][k]
        assert report["per_seed"][k]["headline"][1]["Soft-IoU ID"].startswith(f"{v:.3f} [")
    for s in ("id", "ood"):
        pooled = sec["success_pooled"][s]
        assert pooled["pairs"] == 2 and pooled["afp"]["rollouts"] == 2  # 1 scene seed x 2 training seeds
        assert pooled["afp"]["successes"] == sum(stages[f"eval_afp_{s}_s{k}"]["result"]["successes"] for k in (0, 1))
    assert report["verdicts"] == sec["verdicts"] and all(
        "fewer than 3 seeds" in v for v in sec["verdicts"] if " across " in v)  # two seeds never decide
    html = (out / "report.html").read_text()
    assert "Across 2 training seeds" in html and "(training seed 1)" in html and "not produced" not in html
    assert report["figures"]["seeds"] == str(out / "figures" / "seeds.png") and "alt='measures across training seeds'" in html


def test_two_seed_rerun_resumes_every_stage(two_seed_demo):
    out, _ = two_seed_demo
    before = json.loads((out / "stages.json").read_text())
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(out), *TWO_SEEDS])
    assert r.exit_code == 0, r.output
    assert r.output.count("done earlier") == 22 and " ...\n" not in r.output
    assert json.loads((out / "stages.json").read_text()) == before


def test_preset_option_names_its_mistakes(tmp_path):
    r = CliRunner().invoke(app, ["demo", "--quick", "--out", str(tmp_path / "y"), "--set", "eval.policy_overrides.chunk_size=2"])
    assert r.exit_code == 2 and "only the inference fields" in r.output and not (tmp_path / "y").exists()  # before any stage
    r = CliRunner().invoke(app, ["demo", "--quick", "--preset", "long", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "contradict" in r.output
    r = CliRunner().invoke(app, ["demo", "--preset", "huge", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "huge" in r.output and "long" in r.output


def test_a_resumed_mask_prediction_reports_the_stores_frames(quick_demo, tmp_path):
    """The demo fault campaign killed a demo inside its prediction stage: the resumed stage reported only the
    frames it predicted itself (312 of 474). It reports the store's frames, whatever was skipped."""
    from afp.demo.pipeline import DemoPaths, predict_stage

    src, _ = quick_demo
    stages = json.loads((src / "stages.json").read_text())["stages"]
    paths = DemoPaths(tmp_path / "demo")
    for folder in ("data", "masker", "masks_predicted"):
        shutil.copytree(src / folder, paths.out / folder, symlinks=True)
    first = sorted(paths.predicted_masks.glob("episode_*.safetensors"))[0]
    first.unlink()  # as if the kill came before this episode was written
    checkpoint = stages["masker_train"]["result"]["checkpoint"].replace(str(src), str(paths.out))
    res = predict_stage(checkpoint, paths.train_set, paths.predicted_masks)
    assert res["frames"] == stages["masks_predict"]["result"]["frames"] > 0
    assert first.exists()
