"""The gpu preset's hand-off (afp/demo/gpu.py), end to end on the CPU: pack, the device side through
``scripts/gpu_demo.sh`` (``run --device cpu``), fetch, unpack, and the errors on the way.

What this does not show: that the device image imports the carried wheels, or any GPU rate; only a
device call can (docs/demo.md, the gpu preset).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from afp.demo.config import demo_config
from afp.demo.gpu import HandoffError, pack, unpack
from afp.demo.pipeline import DemoPaths, NeedsDeviceError, finetune_stage, finetune_stages
from afp.demo.stages import STAGES_FILE, StageRunner

REPO = Path(__file__).resolve().parents[2]
TINY = {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "chunk_size": 4, "n_action_steps": 4}


def _demo_before_finetunes(root: Path, toy: Path, steps: int = 4) -> tuple[Path, object]:
    """A demo folder as ``afp demo`` leaves it when it stops before the fine-tunes: config, data, stage record."""
    cfg = demo_config(True, {"masks": "gt", "policy": {"steps": steps, "batch_size": 2, "log_every": 2, "overrides": TINY}})
    demo = root / "demo"
    paths = DemoPaths(demo)
    shutil.copytree(toy, paths.train_set)
    (demo / "demo_config.json").write_text(json.dumps(cfg.model_dump(mode="json")))
    StageRunner(demo, cfg.fingerprint(), 1, log=lambda m: None).run("collect_train", "copy the toy set", lambda: {"path": str(paths.train_set)})
    return demo, cfg


def _device(cmd: list[str], gpu: Path, out: Path, shim: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "AFP_GPU_DIR": str(gpu), "OUT": str(out), "PATH": f"{shim}:{os.environ['PATH']}"}
    return subprocess.run(["bash", str(REPO / "scripts" / "gpu_demo.sh"), *cmd], env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_the_handoff_returns_both_policies_and_records_their_stages(tmp_path: Path, toy_dataset: Path) -> None:
    demo, cfg = _demo_before_finetunes(tmp_path, toy_dataset)
    gpu = tmp_path / "device" / ".gpu"
    plan = pack(demo, REPO, wheels=False, into=gpu, budget_s=1, probe_steps=2, log=lambda m: None)
    assert [r["name"] for r in plan["runs"]] == ["finetune_direct", "finetune_afp"]
    assert plan["loads"] == 1 and (gpu / "load1" / "plan.json").is_file()
    assert any("fetch finetune_afp" in c for c in plan["calls"])
    shim = tmp_path / "bin"
    shim.mkdir()
    # The device's python3 holds torch; here the venv's python does (a wrapper: a link would lose the venv).
    (shim / "python3").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (shim / "python3").chmod(0o755)

    r = _device(["receive"], gpu, tmp_path / "out0", shim)
    assert r.returncode == 0, r.stderr
    assert "ready to run" in r.stdout and not (gpu / "load1").exists()
    # A budget of one second: the rate check stops both runs and names a step count that fits.
    r = _device(["run", "--device", "cpu"], gpu, tmp_path / "out1", shim)
    assert r.returncode == 2 and "past the 1 s budget" in r.stderr and "--set policy.steps=" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1

    plan_file = gpu / "in" / "plan.json"
    plan_file.write_text(json.dumps({**json.loads(plan_file.read_text()), "budget_s": 3600}))
    r = _device(["run", "--device", "cpu"], gpu, tmp_path / "out1", shim)
    assert r.returncode == 0, r.stderr + r.stdout
    r2 = _device(["fetch", "finetune_afp"], gpu, tmp_path / "out2", shim)
    assert r2.returncode == 0, r2.stderr
    for out in ("out1", "out2"):
        files = list((tmp_path / out).iterdir())
        assert 2 <= len(files) <= 8 and all(f.stat().st_size < 16 * 2**20 for f in files)

    recorded = unpack(demo, [tmp_path / "out1", tmp_path / "out2"], log=lambda m: None)
    assert recorded == ["finetune_direct", "finetune_afp"] or sorted(recorded) == ["finetune_afp", "finetune_direct"]
    stages = json.loads((demo / STAGES_FILE).read_text())["stages"]
    for name, policy in (("finetune_direct", "direct"), ("finetune_afp", "afp")):
        res = stages[name]["result"]
        assert res["steps"] == 4 and res["device"]["parallel_runs"] == 2 and res["device"]["gpu"] is None
        assert Path(res["policy"]).is_dir() and Path(res["policy"]).is_relative_to(demo.resolve())
        assert (Path(res["policy"]) / "config.json").is_file()
        assert Path(res["log"]).is_file() and not (demo / "finetune" / policy / "checkpoints").exists()
    assert stages["finetune_afp"]["result"]["afp"]["mode"] == "pcgrad"
    assert stages["finetune_direct"]["result"]["afp"]["mode"] == "off"
    # Unpacking again changes nothing; packing again refuses (nothing left to hand off).
    assert unpack(demo, [tmp_path / "out1"], log=lambda m: None) == []
    with pytest.raises(HandoffError, match="recorded already"):
        pack(demo, REPO, wheels=False, into=tmp_path / "again", log=lambda m: None)


def test_a_damaged_part_is_refused_and_nothing_is_recorded(tmp_path: Path, toy_dataset: Path) -> None:
    demo, cfg = _demo_before_finetunes(tmp_path, toy_dataset)
    returned = tmp_path / "returned"
    returned.mkdir()
    (returned / "finetune_direct.tar.part00").write_bytes(b"not the archive")
    manifest = {"name": "finetune_direct", "title": "t", "fingerprint": cfg.fingerprint(), "device_root": "/x",
                "sha256": "0" * 64, "result": {}, "device": {}, "parts": ["finetune_direct.tar.part00"]}
    (returned / "finetune_direct.json").write_text(json.dumps(manifest))
    with pytest.raises(HandoffError, match="sha256 differs"):
        unpack(demo, [returned], log=lambda m: None)
    assert "finetune_direct" not in json.loads((demo / STAGES_FILE).read_text())["stages"]
    assert not list(demo.glob(".finetune_direct*"))
    (returned / "finetune_direct.json").write_text(json.dumps({**manifest, "fingerprint": "another"}))
    with pytest.raises(HandoffError, match="another demo configuration"):
        unpack(demo, [returned], log=lambda m: None)


def test_pack_names_what_is_missing(tmp_path: Path, toy_dataset: Path) -> None:
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "gpu_demo.py"), "pack", str(tmp_path / "nothing")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "holds no demo" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    demo, cfg = _demo_before_finetunes(tmp_path, toy_dataset)
    stages = json.loads((demo / STAGES_FILE).read_text())
    (demo / STAGES_FILE).write_text(json.dumps({**stages, "stages": {}}))
    with pytest.raises(HandoffError, match=r"collect_train"):
        pack(demo, REPO, wheels=False, into=tmp_path / "g", log=lambda m: None)


def test_gpu_preset_stops_before_its_first_finetune_without_cuda(tmp_path: Path, monkeypatch) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg = demo_config(preset="gpu")
    assert cfg.policy.device == "cuda" and cfg.policy.steps == 10_000
    with pytest.raises(NeedsDeviceError, match="scripts/gpu_demo.py pack"):
        finetune_stage(cfg, DemoPaths(tmp_path / "demo"), "direct", str(tmp_path / "masks"))
    assert not (tmp_path / "demo").exists()
    # Its fine-tune stages are the ones the hand-off runs; the other presets keep their fingerprints.
    assert [r["name"] for r in finetune_stages(cfg)] == ["finetune_direct", "finetune_afp"]
    assert "device" not in demo_config().model_dump()["policy"]
    with pytest.raises(ValueError, match="policy.device"):
        demo_config(overrides={"policy": {"device": "tpu"}})
