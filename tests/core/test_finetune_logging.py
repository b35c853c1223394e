"""`afp finetune`'s TensorBoard events (torch's SummaryWriter), the W&B install hint, and skipped non-finite steps."""

from __future__ import annotations

import importlib.util
import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from afp.config import load_config
from afp.data import batch_indices
from afp.run_log import LogSetupError
from afp.trainer import TrainingError, finetune

TINY_ACT = ["policy.dim_model=32", "policy.n_heads=4", "policy.dim_feedforward=64", "policy.n_encoder_layers=1",
            "policy.chunk_size=1", "policy.n_action_steps=1", "policy.dropout=0"]
BATCH, FRAMES = 4, 12  # the toy dataset: 4 episodes x 12 frames


def _cfg(dataset: Path, out: Path, steps: int, *extra: str):
    return load_config(options={"adapter": "act", "dataset": str(dataset), "output_dir": str(out), "steps": steps,
                                "batch_size": BATCH}, sets=[*TINY_ACT, "afp.lam=10", "log_every=1", *extra])


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="needs afp[log] (tensorboard)")
def test_tensorboard_events_hold_the_logged_scalars_across_a_resume(toy_dataset, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    finetune(_cfg(toy_dataset, out, 4, "save_every=2"), progress=False, stop_after=3)  # saved at 2 and 3
    # An abandoned future: drop the step-3 checkpoint, so the resume restarts from step 2 and redoes step 3.
    shutil.rmtree(out / "checkpoints" / "step_00000003")
    (out / "checkpoints" / "latest").write_text("step_00000002")
    finetune(_cfg(toy_dataset, out, 4, "save_every=2"), progress=False, resume=True)
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/action_loss", "train/afp_loss", "train/cosine", "train/lr", "train/skipped_total"} <= tags
    rows = _rows(out)
    events = acc.Scalars("train/action_loss")
    # One value per step (the resume purged the first attempt's step 3), equal to log.jsonl's.
    assert [e.step for e in events] == [r["step"] for r in rows] == [1, 2, 3, 4]
    for e, r in zip(events, rows):
        assert math.isclose(e.value, r["action_loss"], rel_tol=1e-6)


def test_tensorboard_off_writes_no_events(toy_dataset, tmp_path):
    out = tmp_path / "run"
    finetune(_cfg(toy_dataset, out, 1, "log.tensorboard=false"), progress=False)
    assert not (out / "tensorboard").exists() and len(_rows(out)) == 1


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed")
def test_wandb_asked_for_but_missing_is_a_clear_error_before_anything_is_written(toy_dataset, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(LogSetupError, match="pip install wandb"):
        finetune(_cfg(toy_dataset, out, 1, "log.wandb=true"), progress=False)
    assert not out.exists()


def _nan_episode_dataset(src: Path, dst: Path, episode: int) -> Path:
    """A copy of the toy dataset whose ``episode`` has NaN actions (the rest untouched)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    shutil.copytree(src, dst)
    f = next((dst / "data").glob("*/*.parquet"))
    table = pq.read_table(f)
    col = table.column("action").combine_chunks()
    values = col.flatten().to_numpy(zero_copy_only=False).copy().reshape(len(col), -1)
    values[pc.equal(table.column("episode_index"), episode).to_numpy(zero_copy_only=False)] = float("nan")
    nan_col = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=col.type.value_type), col.type.list_size)
    table = table.set_column(table.schema.get_field_index("action"), table.schema.field("action"), nan_col)
    pq.write_table(table, f)
    return dst


def test_nonfinite_steps_are_skipped_and_counted_or_stop_the_run(toy_dataset, tmp_path):
    """NaN actions in episode 1: by default the first batch with one of its frames stops the run with a
    TrainingError naming the option; with skip_nonfinite those steps make no update and are counted, the
    others train as usual; max_nonfinite_in_row stops a run that keeps failing."""
    data = _nan_episode_dataset(toy_dataset, tmp_path / "nan-data", episode=1)
    steps = 6
    bad = [any(i // FRAMES == 1 for i in batch_indices(s, BATCH, 4 * FRAMES, 0)) for s in range(steps)]
    assert any(bad) and not all(bad), bad  # the seed gives both kinds of step (precondition of the test)
    first_bad = bad.index(True) + 1

    with pytest.raises(TrainingError, match=f"step {first_bad}: the action loss is not finite.*skip_nonfinite=true"):
        finetune(_cfg(data, tmp_path / "stop", steps), progress=False)

    out = tmp_path / "skip"
    res = finetune(_cfg(data, out, steps, "skip_nonfinite=true", "max_nonfinite_in_row=6", "optim.lr=1e-3"),
                   progress=False)
    assert res.skipped == sum(bad) and res.steps_done == steps
    rows = _rows(out)
    assert [r.get("skipped_window", 0) for r in rows] == [int(b) for b in bad]
    assert [("action_loss" in r) for r in rows] == [not b for b in bad]
    assert rows[-1]["skipped_total"] == sum(bad)
    assert json.loads((out / "summary.json").read_text())["skipped_steps"] == sum(bad)
    w = load_file(str(out / "checkpoints" / f"step_{steps:08d}" / "trainable.safetensors"))
    assert all(torch.isfinite(t).all() for t in w.values())

    # A run that keeps hitting bad steps stops after the limit.
    in_row = max(len(r) for r in "".join("x" if b else "." for b in bad).split("."))
    with pytest.raises(TrainingError, match=f"{in_row} steps in a row were not finite"):
        finetune(_cfg(data, tmp_path / "limit", steps, "skip_nonfinite=true", f"max_nonfinite_in_row={in_row}"),
                 progress=False)
