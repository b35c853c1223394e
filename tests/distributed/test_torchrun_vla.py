"""A VLA under torchrun: tiny SmolVLA, 2 processes (gloo, CPU) equal one process on the global batch.

SmolVLA draws flow-matching noise and a time per sample in every training forward. The trainer gives each
sample a seed by its position in the step's global batch (afp.kit.draws) and the SmolVLA adapter reports
the count its loss divides by (non-padded action entries) as ``info["loss_weight"]``, so the split over
ranks (or micro-batches) changes neither the draws nor the loss. The first test shows the two pieces on
one batch (and that without the seeds the split does change the loss, so the check can fail); the others
run the real CLI under torchrun and compare with one process.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_torchrun_finetune import _log_text, _max_diff, _trace, _weights
from test_torchrun_finetune import _single as _act_single
from test_torchrun_finetune import _torchrun as _act_torchrun

# lam balances the tiny build's small AFP gradient against the action gradient, so some steps project.
BASE = ["policy.tiny=true", "afp.lam=3000", "log_every=1", "rank_trace=true", "optim.name=sgd", "optim.momentum=0",
        "optim.lr=0.01", "optim.weight_decay=0", "save_every=1", "keep_checkpoints=3"]
STEPS, BATCH = 3, 4


def _single(dataset: Path, out: Path, steps: int, batch: int, sets: list[str]):
    return _act_single(dataset, out, steps, batch, sets, adapter="smolvla", base=BASE, log=lambda m: None)


@pytest.fixture(scope="module")
def single(toy_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("smolvla") / "single"
    _single(toy_dataset, out, STEPS, BATCH, [])
    return out


def test_split_batches_give_the_whole_batch_loss_only_with_per_sample_seeds(toy_dataset) -> None:
    """Loss of 4 samples == the loss_weight-weighted mean of its two halves' losses, under the per-sample seeds
    (noise and time drawn by position); drawn from the global RNG instead, the halves' draws differ."""
    from torch.utils.data import default_collate

    from afp.data import MaskedLeRobotDataset, load_metadata, sample_seed
    from afp.kit import sample_seeds
    from afp.plugins import get_adapter

    adapter = get_adapter("smolvla")
    meta = load_metadata(str(toy_dataset))
    policy = adapter.build_policy(meta, {"tiny": True})
    policy.train()
    ds = MaskedLeRobotDataset(str(toy_dataset), cameras=adapter.camera_keys(policy),
                              delta_timestamps=adapter.delta_timestamps(policy, meta), require_masks=False)
    # 12-frame episodes, chunks of 4: frame 10's chunk has 2 padded steps, 47's 3, 46's 2 (weights 6 vs 3).
    idx = [10, 3, 47, 46]
    raw = default_collate([ds[i] for i in idx])
    seeds = [sample_seed(0, 5, p) for p in range(4)]

    def loss(rows: slice, seeded: bool) -> tuple[float, float]:
        part = adapter.preprocess(policy, {k: v[rows] for k, v in raw.items()})
        torch.manual_seed(123)  # the same global RNG state for every call
        with sample_seeds(seeds[rows] if seeded else None):
            out = adapter.forward(policy, part, capture=False)
        return float(out.action_loss.detach()), out.info["loss_weight"]

    for seeded in (True, False):
        (whole, w), (a, wa), (b, wb) = loss(slice(0, 4), seeded), loss(slice(0, 2), seeded), loss(slice(2, 4), seeded)
        assert w == wa + wb and wa != wb  # padding makes the halves' weights differ
        combined = (a * wa + b * wb) / w
        print(f"seeded={seeded}: whole {whole:.6f}, halves combined {combined:.6f}")
        if seeded:
            assert abs(whole - combined) < 1e-5 * max(1.0, abs(whole))
        else:
            assert abs(whole - combined) > 1e-3 * abs(whole)


def _torchrun(dataset: Path, out: Path, steps: int, batch: int, sets: list[str]):
    return _act_torchrun(dataset, out, steps, batch, sets, adapter="smolvla", base=BASE, timeout=480)


def test_two_ranks_equal_one_process_smolvla(toy_dataset, single, tmp_path) -> None:
    """3 PCGrad steps of global batch 4 on 2 ranks: the one-process weights, decisions and sample split."""
    multi = tmp_path / "multi"
    proc = _torchrun(toy_dataset, multi, STEPS, BATCH, [])
    assert proc.returncode == 0, _log_text(multi)
    diff = _max_diff(_weights(single, STEPS), _weights(multi, STEPS))
    moved = _max_diff(_weights(single, STEPS), _weights(single, 1))
    print(f"SmolVLA: max |w_2ranks - w_1process| {diff:.3g}; weights moved {moved:.3g} from step 1 to {STEPS}")
    assert diff < 1e-5 and moved > 100 * diff, (diff, moved)
    ref, r0, r1 = _trace(single, 0), _trace(multi, 0), _trace(multi, 1)
    assert [r["step"] for r in ref] == [r["step"] for r in r0] == [r["step"] for r in r1] == [1, 2, 3]
    for a, b, c in zip(ref, r0, r1):
        assert b["projected"] == c["projected"] == a["projected"], (a, b, c)
        assert abs(b["cosine"] - a["cosine"]) < 1e-4 and b["cosine"] == c["cosine"]
        assert b["indices"][0] + c["indices"][0] == a["indices"][0] and not set(b["indices"][0]) & set(c["indices"][0])
    rows_s = [json.loads(x) for x in (single / "log.jsonl").read_text().splitlines()]
    rows_m = [json.loads(x) for x in (multi / "log.jsonl").read_text().splitlines()]
    for a, b in zip(rows_s, rows_m):
        assert abs(a["action_loss"] - b["action_loss"]) < 1e-5 * max(1.0, a["action_loss"])
    print("projected per step:", [r["projected"] for r in ref], "cosines:", [round(r["cosine"], 4) for r in ref])


@pytest.mark.slow
def test_grad_accum_two_equals_a_twice_larger_batch_smolvla(toy_dataset, single, tmp_path) -> None:
    """grad_accum=2 on batch 2 is the update of batch 4 for SmolVLA too (same draws per position)."""
    acc = tmp_path / "accum"
    _single(toy_dataset, acc, STEPS, 2, ["grad_accum=2"])
    diff = _max_diff(_weights(single, STEPS), _weights(acc, STEPS))
    print("SmolVLA grad_accum=2 vs batch x2, max |dw|:", diff)
    assert diff < 1e-5, diff
