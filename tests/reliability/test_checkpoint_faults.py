"""Crash safety of `afp finetune`: SIGKILL at a random moment, SIGTERM, corrupt or stale checkpoint folders.

The runs are the real CLI in a subprocess (ACT adapter, the built-in toy dataset); the reference is an
uninterrupted run with the same configuration, compared bit for bit.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from afp.checkpoint import CheckpointError, has_checkpoints, latest_checkpoint, load_checkpoint, save_checkpoint
from afp.config import load_config
from afp.trainer import finetune

TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=4", "policy.n_action_steps=4"]
STEPS, BATCH = 8, 2
SETS = [*TINY_ACT, "afp.lam=10", "log_every=1", "save_every=2"]


def _cfg(dataset: Path, out: Path):
    return load_config(options={"adapter": "act", "dataset": str(dataset), "output_dir": str(out), "steps": STEPS,
                                "batch_size": BATCH}, sets=SETS)


def _cli(dataset: Path, out: Path, *extra: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "afp.cli.main", "finetune", "--adapter", "act", "--dataset", str(dataset),
            "-o", str(out), "--steps", str(STEPS), "--batch-size", str(BATCH), "--no-progress",
            *sum([["--set", s] for s in SETS], []), *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH", "")])}
    log = open(out.parent / f"{out.name}.{len(list(out.parent.glob(out.name + '.*.log')))}.log", "w")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, text=True)


def _wait(cond, proc: subprocess.Popen, timeout: float = 240) -> None:
    t0 = time.monotonic()
    while not cond():
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before the moment to interrupt it"
        assert time.monotonic() - t0 < timeout, "timed out waiting for the run"
        time.sleep(0.05)


def _logged_steps(out: Path) -> list[int]:
    p = out / "log.jsonl"
    if not p.exists():
        return []
    rows = []
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line)["step"])
        except (json.JSONDecodeError, KeyError):
            pass
    return rows


def _weights(out: Path, step: int) -> dict[str, torch.Tensor]:
    return load_file(str(out / "checkpoints" / f"step_{step:08d}" / "trainable.safetensors"))


def test_sigkill_at_a_random_moment_then_sigterm_then_resume_is_bit_identical(toy_dataset, tmp_path):
    seed = random.randrange(10**6)
    rnd = random.Random(seed)
    straight = tmp_path / "straight"
    ref = finetune(_cfg(toy_dataset, straight), progress=False)

    out = tmp_path / "run"
    # 1. SIGKILL somewhere after the first checkpoint: inside a step, a log write or a checkpoint save. The
    #    moment is random but early enough (step 2-3 logged, then up to 0.5 s) that the resumed run below still
    #    has steps left when SIGTERM reaches it, however loaded the machine is.
    proc = _cli(toy_dataset, out)
    target = rnd.randint(2, 3)
    _wait(lambda: (out / "checkpoints" / "latest").exists() and max(_logged_steps(out), default=0) >= target, proc)
    time.sleep(rnd.uniform(0, 0.5))
    assert proc.poll() is None, f"seed {seed}: run finished before the kill"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = max(_logged_steps(out), default=0)

    # 2. Resume, then SIGTERM it once it is training again: it must save where it stopped and exit 130.
    old_log = (out / "log.jsonl").stat().st_ino  # the resume rewrites the log (a new file) without later rows
    proc = _cli(toy_dataset, out, "--resume")
    resumed = json.loads((latest_checkpoint(out) / "state.json").read_text())["step"]
    _wait(lambda: (out / "log.jsonl").stat().st_ino != old_log and max(_logged_steps(out), default=0) > resumed, proc)
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=240)
    log = sorted(tmp_path.glob("run.*.log"))[-1].read_text()
    assert rc == 130, f"seed {seed}: rc {rc}\n{log[-3000:]}"
    assert "stopped by SIGTERM" in log, log[-3000:]
    stopped = json.loads((out / "checkpoints" / (out / "checkpoints" / "latest").read_text() / "state.json").read_text())
    assert stopped["step"] == max(_logged_steps(out)) > resumed

    # 3. Resume to the end: bit-identical to the uninterrupted run, and no temporary folder left behind.
    res = finetune(_cfg(toy_dataset, out), progress=False, resume=True)
    assert res.steps_done == STEPS and not res.interrupted
    a, b = _weights(straight, STEPS), _weights(out, STEPS)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"seed {seed} (killed near step {killed_at}): {k} differs"
    assert not [p.name for p in (out / "checkpoints").iterdir() if p.name.startswith(".")]
    assert _logged_steps(out) == list(range(1, STEPS + 1))
    # The run's step-1 stats (what the demo reports as "first") survive the resumes (the demo fault
    # campaign found them replaced by the resumed invocation's first step).
    timeless = lambda d: {k: v for k, v in d.items() if k != "step_time"}  # noqa: E731
    assert timeless(res.first) == timeless(ref.first) and "action_loss" in res.first


def test_stale_temps_are_removed_and_a_corrupt_latest_falls_back(toy_dataset, tmp_path):
    out = tmp_path / "run"
    finetune(_cfg(toy_dataset, out), progress=False, stop_after=4)  # checkpoints step 2 and 4 (keep=2)
    ckpts = out / "checkpoints"
    assert (ckpts / "latest").read_text() == "step_00000004"
    # What a save killed half-way leaves: a temporary folder and a temporary pointer.
    (ckpts / ".tmp_step_00000006_12345").mkdir()
    (ckpts / ".tmp_step_00000006_12345" / "trainable.safetensors").write_bytes(b"\0" * 10)
    (ckpts / ".latest.abc.tmp").write_text("step_0000")
    # Flip one byte of the latest checkpoint's weights (same size: only the checksum can tell).
    f = ckpts / "step_00000004" / "optimizer.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match=r"step_00000004 is unusable .*sha256.*falling back to step_00000002"):
        assert latest_checkpoint(out) == ckpts / "step_00000002"
    messages: list[str] = []
    res = finetune(_cfg(toy_dataset, out), progress=False, resume=True, log=messages.append)
    text = "\n".join(messages)
    assert "removed" in text and ".tmp_step_00000006_12345" in text
    assert "falling back to step_00000002" in text and "resumed from" in text and "at step 2" in text
    assert res.steps_done == STEPS
    assert not [p.name for p in ckpts.iterdir() if p.name.startswith(".")]
    assert sorted(p.name for p in ckpts.iterdir()) == ["latest", f"step_{STEPS - 2:08d}", f"step_{STEPS:08d}"]


def _linear_checkpoints(run: Path, steps: list[int]) -> tuple[list, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    named = list(model.named_parameters())
    opt = torch.optim.AdamW(model.parameters())
    for step in steps:
        model(torch.randn(4, 3)).sum().backward()
        opt.step()
        save_checkpoint(run, step=step, named_params=named, optimizer=opt, scheduler=None, config={}, fp="fp", keep=3)
    return named, opt


def test_no_intact_checkpoint_is_a_clear_error_and_changes_nothing(tmp_path):
    named, opt = _linear_checkpoints(tmp_path, [1, 2])
    before = {n: p.detach().clone() for n, p in named}
    (tmp_path / "checkpoints" / "step_00000002" / "state.json").write_text("{not json")
    rng = tmp_path / "checkpoints" / "step_00000001" / "rng.safetensors"
    rng.write_bytes(rng.read_bytes()[:-8])  # truncated
    with pytest.raises(CheckpointError, match=r"no intact checkpoint .*state.json is corrupt.*rng.safetensors does not"):
        latest_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="rng.safetensors does not match its sha256"):
        load_checkpoint(tmp_path / "checkpoints" / "step_00000001", named_params=named, optimizer=opt, scheduler=None,
                        fp="fp")
    assert all(torch.equal(before[n], p) for n, p in named)  # refused before anything was restored
    assert has_checkpoints(tmp_path)


def test_a_missing_latest_pointer_uses_the_newest_complete_folder(tmp_path):
    """A kill between renaming the folder into place and moving ``latest`` (first save: no pointer yet)."""
    _linear_checkpoints(tmp_path, [1, 2])
    (tmp_path / "checkpoints" / "latest").unlink()
    with pytest.warns(UserWarning, match="latest checkpoint \\(none\\) is unusable .*falling back to step_00000002"):
        assert latest_checkpoint(tmp_path) == tmp_path / "checkpoints" / "step_00000002"
    assert latest_checkpoint(tmp_path / "elsewhere") is None


def test_saving_after_a_fallback_drops_the_abandoned_later_checkpoints(tmp_path):
    named, opt = _linear_checkpoints(tmp_path, [1, 2, 3])
    save_checkpoint(tmp_path, step=2, named_params=named, optimizer=opt, scheduler=None, config={}, fp="fp", keep=3)
    ckpts = tmp_path / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["latest", "step_00000001", "step_00000002"]
    assert (ckpts / "latest").read_text() == "step_00000002"
    state = json.loads((ckpts / "step_00000002" / "state.json").read_text())
    assert set(state["files"]) == {"trainable.safetensors", "optimizer.safetensors", "rng.safetensors"}


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_disk_full_during_a_checkpoint_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    import errno

    from afp.atomic import DiskFullError

    named, opt = _linear_checkpoints(tmp_path, [1])
    before = _tree(tmp_path)
    real_save = save_file

    def full_after_weights(tensors, filename, metadata=None):
        if filename.endswith("optimizer.safetensors"):  # the weights went through, then the disk filled up
            Path(filename).write_bytes(b"\0" * 10)
            raise OSError(errno.ENOSPC, "No space left on device")
        real_save(tensors, filename, metadata=metadata)

    monkeypatch.setattr("afp.checkpoint.save_file", full_after_weights)
    with pytest.raises(DiskFullError, match="no space left on the device to write a checkpoint in") as e:
        save_checkpoint(tmp_path, step=2, named_params=named, optimizer=opt, scheduler=None, config={}, fp="fp")
    assert "\n" not in str(e.value)
    assert _tree(tmp_path) == before  # no temporary folder, latest still step 1
    monkeypatch.undo()
    assert latest_checkpoint(tmp_path) == tmp_path / "checkpoints" / "step_00000001"


def test_an_output_folder_under_a_file_is_refused_before_anything_is_written(toy_dataset, tmp_path):
    from afp.errors import UserError

    (tmp_path / "taken").write_text("a file")
    with pytest.raises(UserError, match="part of the path is a file"):
        finetune(_cfg(toy_dataset, tmp_path / "taken" / "run"), progress=False)
    assert _tree(tmp_path) == {"taken": b"a file"}


def test_first_signal_asks_to_stop_a_second_one_acts_at_once():
    from afp.trainer import _StopSignals

    # A known previous SIGINT handler: earlier tests in the same process can leave SIG_IGN there (after an
    # in-process quick `afp demo` it was SIG_IGN, 2026-12-24; source not found yet), and re-raising into an
    # ignored signal raises nothing.
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _first_then_second_signal(_StopSignals)
    finally:
        signal.signal(signal.SIGINT, inherited)


def _first_then_second_signal(_StopSignals) -> None:
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with _StopSignals() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        # Python runs the handler in its main thread at the next check: wait for it (up to 5 s), not a fixed 10 ms.
        for _ in range(500):
            if stop.signum is not None:
                break
            time.sleep(0.01)
        assert stop.signum == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(500):
                time.sleep(0.01)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
