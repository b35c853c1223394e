"""`afp finetune --set fsdp=true` (FSDP2, fully_shard) under torchrun: 2 processes, gloo, CPU, tiny ACT.

The reference is a single-process run of the same configuration (same global batch, dropout off). The
FSDP run trains 2 steps, stops (its last checkpoint is DCP-sharded), and is resumed under FSDP for a 3rd
step; its final policy (gathered to rank 0) must equal the single-process policy after 3 steps to float
tolerance, with the same projection decision and cosine per step on both ranks. A second FSDP run covers
the other branches (weighted mode with grad_accum=2, where each micro-batch takes two sharded backward
passes and the normalisation enters the coefficients at the end). Each torchrun launch costs ~10-25 s of
start-up on a 2-core machine, so there are three.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from afp.checkpoint import CheckpointError
from afp.config import load_config
from afp.fsdp import FSDPError
from afp.trainer import finetune

ROOT = Path(__file__).resolve().parents[2]
# As tests/distributed/test_torchrun_finetune.py: chunk_size=1 (ACT's loss is then a plain mean over samples)
# and plain SGD (its update is linear in the gradient, so float rounding stays rounding).
BASE = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
        "policy.chunk_size=1", "policy.n_action_steps=1", "afp.lam=10", "log_every=1", "rank_trace=true",
        "optim.name=sgd", "optim.momentum=0", "optim.lr=0.01", "optim.weight_decay=0"]


def _torchrun(dataset: Path, out: Path, steps: int, batch: int, sets: list[str], *extra: str) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node 2 -m afp.cli.main finetune ...``; output kept in ``out.log``."""
    args = ["finetune", "--adapter", "act", "--dataset", str(dataset), "-o", str(out), "--steps", str(steps),
            "--batch-size", str(batch), "--no-progress", *sum([["--set", s] for s in [*BASE, *sets]], []), *extra]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "afp.cli.main",
           *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with open(out.parent / f"{out.name}.log", "a") as log:
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, timeout=300)


def _log_text(out: Path) -> str:
    p = out.parent / f"{out.name}.log"
    return p.read_text()[-4000:] if p.exists() else ""


def _single(dataset: Path, out: Path, steps: int, batch: int, sets: list[str], **kw):
    cfg = load_config(options={"adapter": "act", "dataset": str(dataset), "output_dir": str(out), "steps": steps,
                               "batch_size": batch}, sets=[*BASE, *sets])
    return finetune(cfg, progress=False, **kw)


def _trace(out: Path, rank: int) -> list[dict]:
    return [json.loads(x) for x in (out / "ranks" / f"rank{rank}.jsonl").read_text().splitlines()]


def _policy(out) -> dict[str, torch.Tensor]:
    return load_file(str(out / "policy" / "model.safetensors"))


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def test_fsdp_equals_one_process_and_resumes_from_a_sharded_checkpoint(toy_dataset, tmp_path):
    """PCGrad, 2 FSDP steps + resume for a 3rd == 3 single-process steps; decisions equal on both ranks."""
    sets = ["policy.dropout=0", "save_every=2", "seed=3"]  # seed 3: steps 1 and 3 project, step 2 does not
    single = tmp_path / "single"
    _single(toy_dataset, single, 3, 4, sets)

    run = tmp_path / "fsdp"
    proc = _torchrun(toy_dataset, run, 2, 4, [*sets, "fsdp=true"])
    assert proc.returncode == 0, _log_text(run)
    ckpt = run / "checkpoints" / "step_00000002"
    state = json.loads((ckpt / "state.json").read_text())
    assert state["strategy"] == "fsdp" and state["world_size"] == 2
    assert {"dcp/.metadata", "dcp/__0_0.distcp", "dcp/__1_0.distcp", "rng.safetensors"} <= set(state["files"])
    # A replicated resume of sharded state is refused with a message naming the fix.
    with pytest.raises(CheckpointError, match="fsdp=true"):
        _single(toy_dataset, run, 3, 4, sets, resume=True)

    proc = _torchrun(toy_dataset, run, 3, 4, [*sets, "fsdp=true"], "--resume")
    assert proc.returncode == 0, _log_text(run)
    assert "resumed from" in _log_text(run)
    diff = _max_diff(_policy(single), _policy(run))
    print("fsdp (2 steps + resume) vs one process, max |dw| over the saved policy:", diff)
    assert diff < 1e-5, diff
    ref, r0, r1 = _trace(single, 0), _trace(run, 0), _trace(run, 1)
    assert [r["step"] for r in r0] == [r["step"] for r in r1] == [r["step"] for r in ref] == [1, 2, 3]
    for a, b, c in zip(ref, r0, r1):
        assert b["projected"] == c["projected"] == a["projected"], (a, b, c)
        assert b["cosine"] == c["cosine"] and abs(b["cosine"] - a["cosine"]) < 1e-4
        (i0,), (i1,), (i,) = b["indices"], c["indices"], a["indices"]
        assert not set(i0) & set(i1) and i0 + i1 == i
    rows_s = [json.loads(x) for x in (single / "log.jsonl").read_text().splitlines()]
    rows_f = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_f] == [1, 2, 3]
    for a, b in zip(rows_s, rows_f):
        assert abs(a["action_loss"] - b["action_loss"]) < 1e-5 and abs(a["afp_loss"] - b["afp_loss"]) < 1e-5
    print("projected per step:", [r["projected"] for r in ref], "cosines:", [r["cosine"] for r in ref])
    assert {r["projected"] for r in ref} == {0.0, 1.0}  # both decisions occur, so both are compared


@pytest.mark.slow  # the second FSDP launch: deselect with -m "not slow" where the test budget is tight
def test_fsdp_weighted_with_grad_accum_equals_one_process(toy_dataset, tmp_path):
    """Weighted mode, grad_accum=2 (two sharded backward passes per micro-batch, normalised at the end)."""
    sets = ["policy.dropout=0", "save_every=3", "afp.mode=weighted", "grad_accum=2"]
    single, run = tmp_path / "single", tmp_path / "fsdp"
    _single(toy_dataset, single, 3, 2, sets)
    proc = _torchrun(toy_dataset, run, 3, 2, [*sets, "fsdp=true"])
    assert proc.returncode == 0, _log_text(run)
    diff = _max_diff(_policy(single), _policy(run))
    print("fsdp weighted, grad_accum=2 vs one process, max |dw|:", diff)
    assert diff < 1e-5, diff


def test_fsdp_without_torchrun_is_refused(toy_dataset, tmp_path):
    with pytest.raises(FSDPError, match="torchrun --nproc-per-node"):
        _single(toy_dataset, tmp_path / "one", 1, 2, ["fsdp=true"])
