"""`afp diagnose` on the toy dataset with a tiny ACT: report with intervals, overlays, stats helpers."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from afp.cli.main import app
from afp.config import load_config
from afp.diagnose.stats import (
    decides,
    episode_bootstrap,
    mcnemar_exact,
    mean_ci,
    paired_bootstrap,
    paired_success,
    wilson_interval,
)
from afp.trainer import finetune


def test_mean_ci_and_wilson():
    r = mean_ci([1.0, 2.0, 3.0, float("nan")])
    assert r["mean"] == pytest.approx(2.0) and r["n"] == 3 and r["n_excluded"] == 1
    assert r["lo"] < 2.0 < r["hi"] and r["hi"] - 2.0 == pytest.approx(2.0 - r["lo"])
    assert math.isnan(mean_ci([])["mean"])
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2  # 0/20 still leaves up to ~16%
    lo, hi = wilson_interval(10, 20)
    assert lo < 0.5 < hi
    with pytest.raises(ValueError):
        wilson_interval(21, 20)


def test_episode_bootstrap_resamples_episodes_not_frames():
    # two episodes, one with many frames: the mean weighs episodes equally, the interval spans episode means
    vals = [0.0] * 50 + [1.0, 1.0]
    eps = [0] * 50 + [1, 1]
    r = episode_bootstrap(vals, eps)
    assert r["mean"] == pytest.approx(0.5) and r["episodes"] == 2 and r["n"] == 52
    assert r["lo"] == pytest.approx(0.0) and r["hi"] == pytest.approx(1.0)
    # frames within an episode vary, episodes agree: a narrow interval (a frame-level t-interval would be wide)
    vals = [0.0, 1.0] * 10
    eps = sum([[e, e] for e in range(10)], [])
    r = episode_bootstrap(vals, eps)
    assert r["lo"] == r["hi"] == pytest.approx(0.5)
    one = episode_bootstrap([0.2, 0.4, float("nan")], [3, 3, 3])
    assert one["lo"] == one["hi"] == pytest.approx(0.3) and one["n_excluded"] == 1
    assert math.isnan(episode_bootstrap([], [])["mean"])
    with pytest.raises(ValueError):
        episode_bootstrap([1.0], [])


def test_paired_bootstrap_and_mcnemar():
    a = {k: float(k) for k in range(8)}
    b = {k: float(k) + 0.5 for k in range(8)}
    d = paired_bootstrap(a, b)
    assert d["pairs"] == 8 and d["mean"] == pytest.approx(0.5) and d["lo"] == pytest.approx(0.5) == d["hi"]
    assert paired_bootstrap(a, {99: 1.0})["pairs"] == 0
    assert decides(d) and not decides(paired_bootstrap({0: 0.0}, {0: 1.0}))  # one pair: an interval, never a claim
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64)  # 6 discordant pairs, all one way
    assert mcnemar_exact(3, 3) == 1.0
    s = paired_success({i: False for i in range(10)}, {i: i < 6 for i in range(10)})
    assert s["diff"] == pytest.approx(0.6) and s["only_b"] == 6 and s["only_a"] == 0 and s["lo"] > 0
    assert s["mcnemar_p"] == pytest.approx(2 / 64)


def test_diagnose_cli_writes_report_and_overlays(toy_dataset, tmp_path):
    cfg = load_config(options={"adapter": "act", "dataset": str(toy_dataset), "output_dir": str(tmp_path / "run"),
                               "steps": 2, "batch_size": 2},
                      sets=["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64",
                            "policy.n_encoder_layers=1", "policy.chunk_size=4", "policy.n_action_steps=4"])
    res = finetune(cfg, progress=False)
    out = tmp_path / "diag"
    r = CliRunner().invoke(app, ["diagnose", "--adapter", "act", "--policy", f"a={res.policy_dir}",
                                 "--policy", f"b={res.policy_dir}", "--data", f"id={toy_dataset}",
                                 "--data", f"ood={toy_dataset}", "--out", str(out), "--frames", "6"])
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    for p in ("a", "b"):
        for s in ("id", "ood"):
            res = report["results"][p][s]
            si = res["soft_iou"]
            assert si["n"] == 6 and 0 <= si["lo"] <= si["mean"] <= si["hi"] <= 1 and si["episodes"] == res["episodes"] >= 1
            assert res["emd"]["mean"] >= 0
            ae = res["action_error"]
            assert ae["mean"] > 0 and ae["lo"] <= ae["mean"] <= ae["hi"] and set(ae["per_episode"]) <= {"0", "1", "2", "3"}
            assert "cue_share" not in res and res["parts"] == []  # the toy dataset has no part masks
    # the same data under both labels: every OOD-minus-ID gap is exactly zero
    gap = report["gaps"]["a"]["ood"]["action_error"]
    assert gap["mean"] == 0 and gap["lo"] == 0 == gap["hi"] and gap["pairs"] == report["results"]["a"]["id"]["episodes"]
    # same policy, same frames: identical numbers
    assert report["results"]["a"]["id"] == report["results"]["b"]["ood"]
    assert (out / "overlays.png").stat().st_size > 20_000
    assert "Soft-IoU" in r.output and "action error" in r.output
