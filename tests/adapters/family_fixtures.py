"""Shared helpers for the OpenVLA / FastWAM / Motus adapter tests.

Imported by those test modules (tests/adapters has no __init__, so pytest puts this folder on sys.path).
One small afp toy dataset (two 48x48 cameras, masks as features and as a store) is written per test
process into a temporary folder that is removed at exit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from toy_fixtures import one_thread, raw_batch_for, toy_dataset_for, toy_meta_for  # noqa: F401 (fixture)

SEED = 5


def toy_dataset() -> Path:
    return toy_dataset_for(SEED)


def toy_meta() -> Any:
    return toy_meta_for(SEED)


def raw_batch(adapter: Any, policy: torch.nn.Module, indices: tuple[int, ...] = (0, 5, 9)) -> dict[str, Any]:
    """A collated raw batch (images in [0, 1], masks, task strings) as the afp trainer builds it."""
    return raw_batch_for(SEED, adapter, policy, indices)


def evaluate(adapter: Any, policy: torch.nn.Module, seeds: tuple[int, ...] = (0, 1, 2, 3),
             indices: tuple[int, ...] = (0, 3, 6, 9, 12, 15)) -> tuple[float, float]:
    """Mean (policy loss, AFP loss) on fixed frames and fixed noise seeds.

    Diffusion/flow-matching losses swing with the sampled noise level far more than a few dozen steps
    move them, so "the loss fell" is judged on the same frames and the same noise before and after.
    """
    from afp.grounding import afp_loss, pool_mask_to_grid

    raw = raw_batch(adapter, policy, indices)
    masks = {c: raw["observation.afp_mask." + c.split(".")[-1]] for c in adapter.camera_keys(policy)}
    batch = adapter.preprocess(policy, raw)
    acts, afps = [], []
    with torch.no_grad():
        for s in seeds:
            torch.manual_seed(s)
            out = adapter.forward(policy, batch)
            acts.append(float(out.action_loss))
            afps.append(afp_loss(out.attention, pool_mask_to_grid(masks, out.grid)).item())
    return sum(acts) / len(acts), sum(afps) / len(afps)
