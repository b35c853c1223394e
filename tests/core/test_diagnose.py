"""`afp diagnose` on the toy dataset with a tiny ACT: report with intervals, overlays, stats helpers."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from afp.cli.main import app
from afp.config import load_config
from afp.diagnose.stats import mean_ci, wilson_interval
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
            si = report["results"][p][s]["soft_iou"]
            assert si["n"] == 6 and 0 <= si["lo"] <= si["mean"] <= si["hi"] <= 1
            assert report["results"][p][s]["emd"]["mean"] >= 0
    # same policy, same frames: identical numbers
    assert report["results"]["a"]["id"] == report["results"]["b"]["ood"]
    assert (out / "overlays.png").stat().st_size > 20_000
    assert "Soft-IoU" in r.output
