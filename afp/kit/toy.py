"""A tiny policy and a real batch for an adapter, on afp's built-in toy dataset (what contract tests use).

``adapter.tiny_case(workdir)`` (see :class:`afp.kit.base.AdapterBase`) returns a :class:`TinyCase`; an adapter
whose tiny build needs more than ``build_policy(meta, {"tiny": True})`` overrides that method and may still
call :func:`toy_case` for the dataset and batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

__all__ = ["TinyCase", "toy_case", "toy_dataset", "toy_batch"]


@dataclass
class TinyCase:
    """A tiny policy, the dataset it was built for, and one batch (raw and preprocessed) with masks."""

    policy: nn.Module
    batch: dict[str, Any]
    raw: dict[str, Any]
    masks: dict[str, torch.Tensor]
    meta: Any = None
    dataset: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def toy_dataset(workdir: str | Path, *, seed: int = 0, size: int = 48, episodes: int = 2, frames: int = 8) -> Path:
    """afp's two-camera toy LeRobot v3 dataset (masks as features and as a store), built once per folder."""
    from afp.toydata import ToySpec, build_toy_dataset

    root = Path(workdir) / f"toy-{seed}-{size}-{episodes}x{frames}"
    if (root / "meta" / "info.json").exists():
        return root
    return build_toy_dataset(root, ToySpec(episodes=episodes, frames=frames, size=size, seed=seed))


def toy_batch(adapter: Any, policy: nn.Module, dataset: str | Path, meta: Any,
              indices: tuple[int, ...] = (0, 5, 9)) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """A collated raw batch as the trainer builds it, and its masks keyed by the policy's camera keys."""
    from torch.utils.data import default_collate

    from afp.data import MaskedLeRobotDataset
    from afp.mask_store import mask_feature_key

    cameras = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(str(dataset), cameras=cameras, delta_timestamps=adapter.delta_timestamps(policy, meta),
                              masks="feature")
    raw = default_collate([ds[i] for i in indices])
    masks = {c: raw[mask_feature_key(c)] for c in cameras}
    return raw, masks


def toy_case(adapter: Any, workdir: str | Path, overrides: Mapping[str, Any] | None = None, *, seed: int = 0,
             indices: tuple[int, ...] = (0, 5, 9)) -> TinyCase:
    """Build ``adapter``'s policy with ``overrides`` on the toy dataset and preprocess one batch."""
    from afp.data import load_metadata

    root = toy_dataset(workdir, seed=seed)
    meta = load_metadata(str(root))
    torch.manual_seed(seed)
    policy = adapter.build_policy(meta, dict(overrides if overrides is not None else {"tiny": True}))
    raw, masks = toy_batch(adapter, policy, root, meta, indices)
    batch = adapter.preprocess(policy, dict(raw))
    return TinyCase(policy=policy, batch=batch, raw=raw, masks=masks, meta=meta, dataset=root)
