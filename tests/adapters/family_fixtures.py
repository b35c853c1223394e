"""Shared helpers for the OpenVLA / FastWAM / Motus adapter tests.

Imported by those test modules (tests/adapters has no __init__, so pytest puts this folder on sys.path).
One small afp toy dataset (two 48x48 cameras, masks as features and as a store) is written per test
process into a temporary folder that is removed at exit.
"""

from __future__ import annotations

import importlib
from typing import Any

import pytest
import torch
from toy_fixtures import SeededToy, one_thread  # noqa: F401 (fixture)

SEED = 5


toy_dataset, toy_meta, raw_batch = SeededToy(SEED).helpers()


def tiny_adapter_fixtures(adapter_class: str) -> tuple[Any, Any]:
    """Module-scoped ``adapter`` and ``policy`` fixtures for a test module: ``adapter_class`` (``module:Class``,
    imported when first used) and its tiny build on the toy dataset.

    Use as ``adapter, policy = tiny_adapter_fixtures("afp_adapters.motus.adapter:MotusAdapter")``.
    """

    @pytest.fixture(scope="module")
    def adapter() -> Any:
        module, name = adapter_class.split(":")
        return getattr(importlib.import_module(module), name)()

    @pytest.fixture(scope="module")
    def policy(adapter: Any) -> torch.nn.Module:
        return adapter.build_policy(toy_meta(), {"tiny": True})

    return adapter, policy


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
