"""The gpu preset's hand-off (afp/demo/gpu.py), end to end on the CPU: ``afp demo --preset gpu`` stopping
before its fine-tunes, pack (into several loads), the device side through ``scripts/gpu_demo.sh``
(``run --device cpu``, the rate check), fetch, unpack, and the errors on the way.

What this does not show: that the device image imports the carried wheels (``pack`` here leaves them
out), or any GPU rate; only a device call can (docs/demo.md, the gpu preset).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from afp.demo.config import demo_config
from afp.demo.gpu import (
    CALL_BYTES,
    HANDOFF,
    HandoffError,
    _names_before_finetune,
    pack,
    project_seconds,
    tree_bytes,
    unpack,
)
from afp.demo.pipeline import DemoPaths, NeedsDeviceError, finetune_stage, finetune_stages
from afp.demo.stages import STAGES_FILE, StageRunner

REPO = Path(__file__).resolve().parents[2]
TINY = {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "chunk_size": 4, "n_action_steps": 4}


def _gpu_demo_before_finetunes(root: Path, toy: Path, steps: int = 24) -> tuple[Path, object]:
    """A ``--preset gpu`` demo folder as ``afp demo`` leaves it without CUDA: config, the fine-tuning set, a
    predicted-mask store (here the toy set's own masks, copied where the masker's go) and the stages before
    the fine-tunes recorded."""
    cfg = demo_config(preset="gpu", overrides={"data": {"size": 64}, "policy": {
        "steps": steps, "batch_size": 2, "log_every": 4, "num_workers": 1, "overrides": TINY}})
    demo = root / "demo"
    paths = DemoPaths(demo)
    shutil.copytree(toy, paths.train_set)
    shutil.copytree(toy / "afp_masks", paths.predicted_masks)
    (demo / "demo_config.json").write_text(json.dumps(cfg.model_dump(mode="json")))
    names = _names_before_finetune(cfg)
    runner = StageRunner(demo, cfg.fingerprint(), len(names), log=lambda m: None)
    for name in names:
        runner.run(name, name, lambda: {"path": str(paths.train_set), "checkpoint": "none", "store": str(paths.predicted_masks)})
    return demo, cfg


def _device(cmd: list[str], gpu: Path, out: Path, shim: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "AFP_GPU_DIR": str(gpu), "OUT": str(out), "PATH": f"{shim}:{os.environ['PATH']}"}
    return subprocess.run(["bash", str(REPO / "scripts" / "gpu_demo.sh"), *cmd], env=env, capture_output=True, text=True)


@pytest.mark.slow
def test_the_handoff_returns_both_policies_and_records_their_stages(tmp_path: Path, toy_dataset: Path) -> None:
    demo, cfg = _gpu_demo_before_finetunes(tmp_path, toy_dataset)
    gpu = tmp_path / "device" / ".gpu"
    # A call this small (200 kB beside the code) cuts the toy set into several loads.
    small = tree_bytes(REPO) + 2**20 + 200_000
    plan = pack(demo, REPO, wheels=False, into=gpu, budget_s=1, probe_steps=8, call_bytes=small, log=lambda m: None)
    assert [r["name"] for r in plan["runs"]] == ["finetune_direct", "finetune_afp"]
    assert plan["loads"] >= 3 and sorted(p.name for p in gpu.iterdir()) == [f"load{k}" for k in range(1, plan["loads"] + 1)]
    assert all(sum(f.stat().st_size for f in (gpu / f"load{k}").iterdir()) < 200_000 + 10_000 for k in range(1, plan["loads"] + 1))
    assert any("fetch finetune_afp" in c for c in plan["calls"]) and (demo / HANDOFF).is_file()
    shim = tmp_path / "bin"
    shim.mkdir()
    # The device's python3 holds torch; here the venv's python does (a wrapper: a link would lose the venv).
    (shim / "python3").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (shim / "python3").chmod(0o755)

    # Loads arrive one call at a time: with only the first in, receive counts and run refuses.
    hold = tmp_path / "hold"
    hold.mkdir()
    for k in range(2, plan["loads"] + 1):
        (gpu / f"load{k}").rename(hold / f"load{k}")
    r = _device(["receive"], gpu, tmp_path / "o", shim)
    assert r.returncode == 0 and "received" in r.stdout and "ready to run" not in r.stdout, r.stderr
    r = _device(["run", "--device", "cpu"], gpu, tmp_path / "o", shim)
    assert r.returncode == 2 and "have not arrived" in r.stderr, r.stderr
    for k in range(2, plan["loads"] + 1):
        (hold / f"load{k}").rename(gpu / f"load{k}")
    r = _device(["receive"], gpu, tmp_path / "o", shim)
    assert r.returncode == 0, r.stderr
    assert "ready to run" in r.stdout and not list(gpu.glob("load*"))
    # A budget of one second: the rate check, after the 8th step of 24, stops both runs and names a step count.
    r = _device(["run", "--device", "cpu"], gpu, tmp_path / "out1", shim)
    assert r.returncode == 2 and "past the 1 s budget" in r.stderr and "--set policy.steps=" in r.stderr, r.stderr + r.stdout
    assert len(r.stderr.strip().splitlines()) == 1

    plan_file = gpu / "in" / "plan.json"
    plan_file.write_text(json.dumps({**json.loads(plan_file.read_text()), "budget_s": 500}))
    r = _device(["run", "--device", "cpu"], gpu, tmp_path / "out1", shim)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "steps/s for the slowest of 2 parallel runs" in r.stdout
    r2 = _device(["fetch", "finetune_afp"], gpu, tmp_path / "out2", shim)
    assert r2.returncode == 0, r2.stderr
    for out in ("out1", "out2"):
        files = list((tmp_path / out).iterdir())
        assert 2 <= len(files) <= 8 and all(f.stat().st_size < 16 * 2**20 for f in files)

    recorded = unpack(demo, [tmp_path / "out1", tmp_path / "out2"], log=lambda m: None)
    assert sorted(recorded) == ["finetune_afp", "finetune_direct"]
    stages = json.loads((demo / STAGES_FILE).read_text())["stages"]
    for name, policy in (("finetune_direct", "direct"), ("finetune_afp", "afp")):
        res = stages[name]["result"]
        assert stages[name]["where"] == "device"
        assert res["steps"] == 24 and res["device"]["parallel_runs"] == 2 and res["device"]["gpu"] is None
        assert Path(res["policy"]).is_dir() and Path(res["policy"]).is_relative_to(demo.resolve())
        assert res["masks"] == str(DemoPaths(demo.resolve()).predicted_masks)
        assert Path(res["log"]).is_file() and not (demo / "finetune" / policy / "checkpoints").exists()
    assert stages["finetune_afp"]["result"]["afp"]["mode"] == "pcgrad"
    assert stages["finetune_direct"]["result"]["afp"]["mode"] == "off"
    assert not [p for p in demo.iterdir() if p.name.startswith(".")]

    # A policy saved on a CUDA device names it in its config; here, without one, both loaders still load it.
    from afp.data import load_metadata
    from afp.plugins import get_adapter
    from afp.sim.evaluate import load_policy_for_eval

    saved = Path(stages["finetune_afp"]["result"]["policy"])
    for f in ("config.json", "policy_preprocessor.json"):
        (saved / f).write_text((saved / f).read_text().replace('"device": "cpu"', '"device": "cuda"'))
    get_adapter("act").load_policy(str(saved), load_metadata(str(DemoPaths(demo).train_set)))
    assert str(load_policy_for_eval(saved).device) == "cpu"

    # Unpacking again changes nothing; packing again refuses (nothing left to hand off).
    assert unpack(demo, [tmp_path / "out1"], log=lambda m: None) == []
    with pytest.raises(HandoffError, match="recorded already"):
        pack(demo, REPO, wheels=False, into=tmp_path / "again", log=lambda m: None)


def test_damaged_missing_or_foreign_returns_are_refused_and_nothing_is_recorded(tmp_path: Path, toy_dataset: Path) -> None:
    demo, cfg = _gpu_demo_before_finetunes(tmp_path, toy_dataset)
    with pytest.raises(HandoffError, match="never packed"):
        unpack(demo, [tmp_path], log=lambda m: None)
    (demo / HANDOFF).write_text(json.dumps({"handoff": "abc", "artifacts": []}))
    returned = tmp_path / "returned"
    returned.mkdir()
    (returned / "finetune_direct.tar.part00").write_bytes(b"not the archive")
    manifest = {"name": "finetune_direct", "title": "t", "fingerprint": cfg.fingerprint(), "handoff": "abc",
                "device_root": "/x", "sha256": "0" * 64, "result": {}, "device": {},
                "parts": ["finetune_direct.tar.part00", "finetune_direct.tar.part01"]}
    (returned / "finetune_direct.json").write_text(json.dumps(manifest))
    with pytest.raises(HandoffError, match="part01 did not arrive"):
        unpack(demo, [returned], log=lambda m: None)
    (returned / "finetune_direct.json").write_text(json.dumps({**manifest, "parts": manifest["parts"][:1]}))
    with pytest.raises(HandoffError, match="sha256 differs"):
        unpack(demo, [returned], log=lambda m: None)
    for bad, match in (({"handoff": "another"}, "another pack"), ({"fingerprint": "x"}, "another demo"),
                       ({"name": "finetune_other"}, "not a fine-tune stage")):
        (returned / "finetune_direct.json").write_text(json.dumps({**manifest, **bad}))
        with pytest.raises(HandoffError, match=match):
            unpack(demo, [returned], log=lambda m: None)
    assert "finetune_direct" not in json.loads((demo / STAGES_FILE).read_text())["stages"]
    assert not [p for p in demo.iterdir() if p.name.startswith(".")]


def test_pack_names_what_is_missing_and_keeps_a_previous_pack(tmp_path: Path, toy_dataset: Path) -> None:
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "gpu_demo.py"), "pack", str(tmp_path / "nothing")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "holds no demo" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    demo, cfg = _gpu_demo_before_finetunes(tmp_path, toy_dataset)
    gpu = tmp_path / "g"
    pack(demo, REPO, wheels=False, into=gpu, log=lambda m: None)
    before = sorted(p.name for p in gpu.rglob("*"))
    with pytest.raises(HandoffError, match="--budget 900"):
        pack(demo, REPO, wheels=False, into=gpu, budget_s=900, log=lambda m: None)
    with pytest.raises(HandoffError, match="no room"):
        pack(demo, REPO, wheels=False, into=gpu, call_bytes=tree_bytes(REPO), log=lambda m: None)
    assert sorted(p.name for p in gpu.rglob("*")) == before and not (tmp_path / "g.building").exists()
    stages = json.loads((demo / STAGES_FILE).read_text())
    (demo / STAGES_FILE).write_text(json.dumps({**stages, "stages": {}}))
    with pytest.raises(HandoffError, match=r"collect_train"):
        pack(demo, REPO, wheels=False, into=gpu, log=lambda m: None)
    assert CALL_BYTES == 64 * 2**20


def test_only_a_cuda_demo_is_handed_off(tmp_path: Path) -> None:
    cfg = demo_config(True)
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "demo_config.json").write_text(json.dumps(cfg.model_dump(mode="json")))
    (demo / STAGES_FILE).write_text(json.dumps({"fingerprint": cfg.fingerprint(), "stages": {}}))
    with pytest.raises(HandoffError, match="not on a CUDA device"):
        pack(demo, REPO, wheels=False, into=tmp_path / "g", log=lambda m: None)


def test_afp_demo_gpu_stops_before_its_first_finetune_without_cuda(tmp_path: Path, toy_dataset: Path, monkeypatch) -> None:
    import torch

    from afp.cli.main import app

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    demo, cfg = _gpu_demo_before_finetunes(tmp_path, toy_dataset)
    overrides = ["--set", "data.size=64", "--set", "policy.steps=24", "--set", "policy.batch_size=2", "--set", "policy.log_every=4",
                 "--set", "policy.num_workers=1", "--set", f"policy.overrides={json.dumps(TINY)}"]
    r = CliRunner().invoke(app, ["demo", "--preset", "gpu", "--out", str(demo), *overrides])
    assert r.exit_code == 2, r.output
    assert "no CUDA device" in r.output and "scripts/gpu_demo.py pack" in r.output and "Traceback" not in r.output
    assert not (demo / "finetune").exists()
    with pytest.raises(NeedsDeviceError):
        finetune_stage(cfg, DemoPaths(demo), "direct", str(DemoPaths(demo).predicted_masks))


def test_rate_projection_reads_windows_and_presets_keep_their_fingerprints() -> None:
    # Two runs logged every 100 steps; each row's wall_s is its window's time, not the time since the start.
    direct = [{"step": 100, "wall_s": 5.0, "steps_in_window": 100}, {"step": 200, "wall_s": 4.0, "steps_in_window": 100}]
    afp = [{"step": 100, "wall_s": 9.0, "steps_in_window": 100}, {"step": 200, "wall_s": 8.0, "steps_in_window": 100}]
    projected, per_step = project_seconds([direct, afp], elapsed=30.0, steps=10_000)
    assert per_step == pytest.approx(0.08) and projected == pytest.approx(30.0 + 0.08 * 9_800)
    cfg = demo_config(preset="gpu")
    assert cfg.policy.device == "cuda" and cfg.policy.steps == 10_000
    assert [r["name"] for r in finetune_stages(cfg)] == ["finetune_direct", "finetune_afp"]
    # The fields the gpu preset added are left out of the other presets' dumps: their fingerprints (and resumes) hold.
    assert {"full": demo_config().fingerprint(), "quick": demo_config(True).fingerprint(),
            "long": demo_config(preset="long").fingerprint()} == {"full": "65f490d5713bde01", "quick": "8d9f374abb986455",
                                                                  "long": "f745adc720cdc52b"}
    with pytest.raises(ValueError, match="policy.device"):
        demo_config(overrides={"policy": {"device": "tpu"}})
    from afp.study.config import StudyConfig

    with pytest.raises(ValueError, match="afp demo options"):
        StudyConfig.model_validate({"policy": {"device": "cuda"}})
