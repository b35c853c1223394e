"""`afp finetune` under torchrun and accelerate launch: 2 processes, gloo, CPU, tiny ACT on the toy dataset.

The reference is a single-process run of the same configuration (same global batch), shared by the tests
that compare with it. With dropout off the weights after K steps agree to float tolerance (sums over two
ranks round differently), the projection decision of every step is the same on both ranks and in the
single process, the ranks' sample indices split the single-process batch, and a 2-rank checkpoint resumes
in one process as the one-process run. Runs are the real CLI under the real launchers (`python -m
torch.distributed.run`, `accelerate launch`); each launch costs ~10 s of start-up on an idle 2-core machine
(far more under load), so there are few.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from afp.checkpoint import CheckpointError
from afp.config import load_config
from afp.curves import read_jsonl
from afp.trainer import finetune

ROOT = Path(__file__).resolve().parents[2]
# chunk_size=4 on 12-frame episodes: the chunks of an episode's last 3 frames are padded, and LeRobot's ACT
# divides its L1 loss by the non-padded action entries; the ACT adapter reports that count as
# info["loss_weight"], which the trainer weights each rank's loss by, so padded batches are exact too.
TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]
# SGD, not Adam: Adam's first steps move each weight by about +-lr whatever the gradient's size, so the float
# rounding of a near-zero gradient entry (sum of two halves vs one sum) becomes an lr-sized difference; SGD's
# update is linear in the gradient, so rounding stays rounding.
BASE = [*TINY_ACT, "afp.lam=10", "log_every=1", "rank_trace=true", "optim.name=sgd", "optim.momentum=0",
        "optim.lr=0.01", "optim.weight_decay=0"]


def _args(dataset: Path, out: Path, steps: int, batch: int, sets: list[str], adapter: str = "act",
          base: list[str] | None = None) -> list[str]:
    base = BASE if base is None else base
    return ["finetune", "--adapter", adapter, "--dataset", str(dataset), "-o", str(out), "--steps", str(steps),
            "--batch-size", str(batch), "--no-progress", *sum([["--set", s] for s in [*base, *sets]], [])]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launcher(kind: str) -> list[str]:
    """The launcher's command line for 2 processes on this machine (gloo on the CPU)."""
    if kind == "torchrun":
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    # accelerate's own default port (29500) may be taken by a neighbouring test run: give it a free one.
    return [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
            "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
            "--main_process_port", str(_free_port())]


def _torchrun(dataset: Path, out: Path, steps: int, batch: int, sets: list[str], *extra: str,
              wait: bool = True, launcher: str = "torchrun", adapter: str = "act", base: list[str] | None = None,
              timeout: float = 240) -> subprocess.Popen | subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node 2 -m afp.cli.main finetune ...`` (stdout+stderr in a log file);
    ``launcher="accelerate"``: the same under ``accelerate launch --multi_gpu --num_processes 2``."""
    cmd = [*_launcher(launcher), "-m", "afp.cli.main", *_args(dataset, out, steps, batch, sets, adapter, base), *extra]
    logf = open(out.parent / f"{out.name}.{len(list(out.parent.glob(out.name + '.*.log')))}.log", "w")
    proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=_env(), text=True, cwd=ROOT)
    if not wait:
        return proc
    proc.wait(timeout=timeout)
    return proc


def _log_text(out: Path) -> str:
    logs = sorted(out.parent.glob(out.name + ".*.log"))
    return logs[-1].read_text()[-4000:] if logs else ""


def _single(dataset: Path, out: Path, steps: int, batch: int, sets: list[str], adapter: str = "act",
            base: list[str] | None = None, **kw):
    cfg = load_config(options={"adapter": adapter, "dataset": str(dataset), "output_dir": str(out), "steps": steps,
                               "batch_size": batch}, sets=[*(BASE if base is None else base), *sets])
    return finetune(cfg, progress=False, **kw)


def _trace(out: Path, rank: int) -> list[dict]:
    return read_jsonl(out / "ranks" / f"rank{rank}.jsonl")  # skips a line being written


def _weights(out: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(str(out / "checkpoints" / f"step_{step:08d}" / "trainable.safetensors"))


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


REF_STEPS, REF_BATCH = 5, 4


@pytest.fixture(scope="module")
def reference(toy_dataset, tmp_path_factory) -> Path:
    """One process, dropout off, global batch 4: a checkpoint after each of 5 steps (what the launches match)."""
    out = tmp_path_factory.mktemp("reference") / "single"
    _single(toy_dataset, out, REF_STEPS, REF_BATCH, ["policy.dropout=0", "save_every=1", f"keep_checkpoints={REF_STEPS}"])
    return out


def test_two_ranks_equal_one_process_on_the_global_batch(toy_dataset, reference, tmp_path):
    """PCGrad, dropout off, K=3 steps of global batch 4: weights, decisions and sample split as one process.
    Then the 2-rank checkpoint resumes in one process (same global batch) to step 5: as the one-process run."""
    steps, batch, sets = 3, REF_BATCH, ["policy.dropout=0", "save_every=3"]
    single = reference
    multi = tmp_path / "multi"
    proc = _torchrun(toy_dataset, multi, steps, batch, sets)
    assert proc.returncode == 0, _log_text(multi)

    w1, w2 = _weights(single, steps), _weights(multi, steps)
    diff = _max_diff(w1, w2)
    print("max |w_2ranks - w_1process|:", diff)
    assert diff < 1e-5, diff
    assert (multi / "policy" / "model.safetensors").exists()
    ref, r0, r1 = _trace(single, 0)[:steps], _trace(multi, 0), _trace(multi, 1)
    assert [r["step"] for r in ref] == [r["step"] for r in r0] == [r["step"] for r in r1] == [1, 2, 3]
    assert {r["world"] for r in r0 + r1} == {2} and {r["world"] for r in ref} == {1}
    for a, b, c in zip(ref, r0, r1):
        # One decision per step, the same on both ranks (from the same all-reduced gradients) and as one process.
        assert b["projected"] == c["projected"] == a["projected"], (a, b, c)
        assert b["cosine"] == c["cosine"] and abs(b["cosine"] - a["cosine"]) < 1e-4
        (i0,), (i1,), (i,) = b["indices"], c["indices"], a["indices"]
        assert len(i0) == len(i1) == 2 and not set(i0) & set(i1) and i0 + i1 == i
    # Rank 0 alone logs: one log with the global-batch losses, equal to the single process's.
    rows_s = [json.loads(x) for x in (single / "log.jsonl").read_text().splitlines()]
    rows_m = [json.loads(x) for x in (multi / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_m] == [1, 2, 3]
    for a, b in zip(rows_s, rows_m):
        assert abs(a["action_loss"] - b["action_loss"]) < 1e-5 and abs(a["afp_loss"] - b["afp_loss"]) < 1e-5
    print("projected per step:", [r["projected"] for r in ref], "cosines:", [r["cosine"] for r in ref])

    # Another world size, the same global batch: the 2-rank checkpoint continues in one process.
    resumed = _single(toy_dataset, multi, REF_STEPS, batch, ["policy.dropout=0", f"save_every={REF_STEPS}"], resume=True)
    assert resumed.steps_done == REF_STEPS
    diff = _max_diff(_weights(single, REF_STEPS), _weights(multi, REF_STEPS))
    print("2 ranks to step 3, then 1 process to step 5, vs 1 process throughout: max |dw|", diff)
    assert diff < 1e-5, diff
    assert [r["step"] for r in _trace(multi, 0)] == list(range(1, REF_STEPS + 1))
    assert [r["indices"] for r in _trace(multi, 0)[steps:]] == [r["indices"] for r in _trace(single, 0)[steps:]]


def test_grad_accum_two_equals_a_twice_larger_batch(toy_dataset, tmp_path):
    """grad_accum=2 on batch 2 is the update of batch 4 (same samples; PCGrad on the whole step's gradients)."""
    big, acc = tmp_path / "big", tmp_path / "accum"
    _single(toy_dataset, big, 3, 4, ["policy.dropout=0", "save_every=3"])
    _single(toy_dataset, acc, 3, 2, ["policy.dropout=0", "save_every=3", "grad_accum=2"])
    diff = _max_diff(_weights(big, 3), _weights(acc, 3))
    print("grad_accum=2 vs batch x2, max |dw|:", diff)
    assert diff < 1e-5, diff
    for a, b in zip(_trace(big, 0), _trace(acc, 0)):
        assert b["indices"] == [a["indices"][0][:2], a["indices"][0][2:]]
        assert a["projected"] == b["projected"] and abs(a["cosine"] - b["cosine"]) < 1e-4


def _wait(cond, proc: subprocess.Popen, timeout: float = 240) -> None:
    t0 = time.monotonic()
    while not cond():
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before the moment to interrupt it"
        assert time.monotonic() - t0 < timeout, "timed out waiting for the run"
        time.sleep(0.02)


def test_kill_one_rank_then_resume_continues_from_the_last_checkpoint(toy_dataset, tmp_path):
    """Dropout on, grad_accum=2: SIGKILL rank 1 mid-run, resume, SIGTERM rank 1 alone (the stop is agreed:
    both ranks save at the same step): that checkpoint is bit-identical to the uninterrupted 2-rank run's at
    the same step (each rank's randomness is a function of (seed, step, rank)); a changed batch is refused."""
    steps, batch = 8, 2
    sets = ["save_every=2", "grad_accum=2", "optim.lr=0.001"]  # dropout stays on (ACT's default 0.1)
    ref = tmp_path / "ref"  # a checkpoint at every step (save_every and keep_checkpoints may differ on resume)
    proc = _torchrun(toy_dataset, ref, steps, batch, sets + ["save_every=1", f"keep_checkpoints={steps}"])
    assert proc.returncode == 0, _log_text(ref)

    out = tmp_path / "run"
    proc = _torchrun(toy_dataset, out, steps, batch, sets, wait=False)
    _wait(lambda: len(_trace(out, 1)) >= 3, proc)  # past the step-2 checkpoint
    os.kill(_trace(out, 1)[-1]["pid"], signal.SIGKILL)
    assert proc.wait(timeout=120) != 0
    killed_at = len(_trace(out, 1))
    assert killed_at < steps, "the run finished before the kill"

    with pytest.raises(CheckpointError, match="batch_size: checkpoint 2 vs now 4"):  # a mismatched config
        _single(toy_dataset, out, steps, 4, sets, resume=True)

    old_pid = _trace(out, 1)[-1]["pid"]
    proc = _torchrun(toy_dataset, out, steps, batch, sets, "--resume", wait=False)
    resumed = json.loads((out / "checkpoints" / (out / "checkpoints" / "latest").read_text() / "state.json").read_text())
    _wait(lambda: bool(_trace(out, 1)) and _trace(out, 1)[-1]["pid"] != old_pid
          and _trace(out, 1)[-1]["step"] > resumed["step"], proc)
    os.kill(_trace(out, 1)[-1]["pid"], signal.SIGTERM)  # rank 1 only
    proc.wait(timeout=120)
    log = _log_text(out)
    assert "stopped by a signal to another process" in log, log
    stopped = json.loads((out / "checkpoints" / (out / "checkpoints" / "latest").read_text() / "state.json").read_text())
    at = stopped["step"]
    assert stopped["world_size"] == 2 and at == _trace(out, 0)[-1]["step"] == _trace(out, 1)[-1]["step"] > resumed["step"]
    a, b = _weights(ref, at), _weights(out, at)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"killed at step {killed_at}, stopped at {at}: {k} differs"
    assert [r["step"] for r in _trace(out, 0)] == list(range(1, at + 1))
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == list(range(1, at + 1))


def test_two_ranks_without_afp_equal_one_process(toy_dataset, tmp_path):
    """afp.mode=off: one backward per rank and the trainer's own all-reduce of the gradients (no DDP)."""
    steps, batch, sets = 3, 4, ["policy.dropout=0", "save_every=3", "afp.mode=off", "masks=none"]
    single, multi = tmp_path / "single", tmp_path / "multi"
    _single(toy_dataset, single, steps, batch, sets)
    proc = _torchrun(toy_dataset, multi, steps, batch, sets)
    assert proc.returncode == 0, _log_text(multi)
    diff = _max_diff(_weights(single, steps), _weights(multi, steps))
    print("mode=off, max |w_2ranks - w_1process|:", diff)
    assert diff < 1e-5, diff
    moved = _max_diff(_weights(single, steps), {k: torch.zeros_like(v) for k, v in _weights(single, steps).items()})
    assert moved > 1e-3  # the comparison is not between untrained weights


def test_accelerate_launch_two_processes_equal_one_process(toy_dataset, reference, tmp_path):
    """`accelerate launch --multi_gpu --num_processes 2` (torchrun with gloo underneath) sets the same
    environment: 2 steps of global batch 4 give the single-process weights, with a disjoint index split."""
    steps, sets = 2, ["policy.dropout=0", "save_every=2"]
    multi = tmp_path / "accel"
    proc = _torchrun(toy_dataset, multi, steps, REF_BATCH, sets, launcher="accelerate")
    assert proc.returncode == 0, _log_text(multi)
    diff = _max_diff(_weights(reference, steps), _weights(multi, steps))
    print("accelerate launch, max |w_2ranks - w_1process|:", diff)
    assert diff < 1e-5, diff
    r0, r1 = _trace(multi, 0), _trace(multi, 1)
    assert {r["world"] for r in r0 + r1} == {2} and [r["step"] for r in r0] == [r["step"] for r in r1] == [1, 2]
    for a, b, c in zip(_trace(reference, 0), r0, r1):
        assert b["indices"][0] + c["indices"][0] == a["indices"][0] and b["projected"] == c["projected"] == a["projected"]


@pytest.mark.slow
def test_two_ranks_under_bf16_autocast_follow_one_process(toy_dataset, tmp_path):
    """amp=bf16 on 2 ranks: the same PCGrad decisions as one process, weights within bf16's rounding.

    A bf16 forward on half the batch rounds differently from one on the whole batch (kernel blocking), and
    the rounding grows through the backward: in ONE process, grad_accum=2 x batch 2 vs batch 4 under bf16
    differs by 4.8% in the step-2 update (2026-12-24, this CPU; float32: 4e-6). Two ranks differ from one
    process by as much (4.4%), so the bound is bf16's split noise; a lost or double-counted rank would be
    ~50-100%."""
    steps, batch, sets = 2, 4, ["policy.dropout=0", "save_every=1", "keep_checkpoints=2", "amp=bf16"]
    single, multi = tmp_path / "single", tmp_path / "multi"
    _single(toy_dataset, single, steps, batch, sets)
    proc = _torchrun(toy_dataset, multi, steps, batch, sets)
    assert proc.returncode == 0, _log_text(multi)
    w1, w2 = _weights(single, steps), _weights(multi, steps)
    diff = _max_diff(w1, w2)
    # Step 2's update, 2 ranks vs 1 process, relative to its size over all weights.
    u1 = {k: w1[k] - _weights(single, 1)[k] for k in w1}
    u2 = {k: w2[k] - _weights(multi, 1)[k] for k in w2}
    rel = (sum(float((u1[k] - u2[k]).pow(2).sum()) for k in u1) / sum(float(u1[k].pow(2).sum()) for k in u1)) ** 0.5
    print(f"bf16: max |w_2ranks - w_1process| {diff:.3g}; step-2 update, relative difference {rel:.3g}")
    assert diff < 5e-4 and rel < 0.15, (diff, rel)
    ref, r0, r1 = _trace(single, 0), _trace(multi, 0), _trace(multi, 1)
    for a, b, c in zip(ref, r0, r1):
        assert b["projected"] == c["projected"] and b["cosine"] == c["cosine"]
        assert abs(b["cosine"] - a["cosine"]) < 1e-2
