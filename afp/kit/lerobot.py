"""Shared plumbing for adapters that wrap LeRobot policies (SmolVLA, pi0.5, ACT, FastWAM, ...).

It keeps each policy's own pipeline: features come from the dataset (minus afp's mask features, which are
not policy inputs), the policy's own pre/post processors do normalisation and tokenisation, and the final
save is LeRobot's native ``save_pretrained`` layout, so ``PreTrainedPolicy.from_pretrained`` and
``make_pre_post_processors(pretrained_path=...)`` load it without afp. ``lerobot`` is imported inside
functions only.
"""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from afp.extras import require_package

MASK_PREFIX = "observation.afp_mask."


def is_mask_key(key: str) -> bool:
    return key.startswith(MASK_PREFIX)


def policy_features(dataset_features: Mapping[str, dict]) -> dict[str, Any]:
    """LeRobot policy features of a dataset, leaving afp mask features out of the policy's inputs."""
    require_package("lerobot", "lerobot")
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = {k: v for k, v in dataset_features.items() if not is_mask_key(k)}
    return dataset_to_policy_features(feats)


def set_dataset_features(cfg: Any, dataset_meta: Any) -> None:
    """Point a policy config's input/output features at a dataset's (mask features left out)."""
    from lerobot.configs.types import FeatureType

    feats = policy_features(dataset_meta.features)
    cfg.output_features = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in feats.items() if k not in cfg.output_features}


def make_config(policy_type: str, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> Any:
    """A ``PreTrainedConfig`` of ``policy_type`` with features from ``dataset_meta`` and overrides applied."""
    require_package("lerobot", "lerobot")
    from lerobot.policies.factory import make_policy_config

    cfg = make_policy_config(policy_type, **dict(overrides or {}))
    set_dataset_features(cfg, dataset_meta)
    return cfg


class LeRobotPolicyIO:
    """Builds/loads a LeRobot policy with its processors and remembers them per policy instance.

    One object can serve several policies (a weak map keeps each policy's processors), so an adapter can
    hold a single ``LeRobotPolicyIO`` and stay stateless from the trainer's point of view.
    """

    def __init__(self, policy_type: str) -> None:
        self.policy_type = policy_type
        self._processors: "weakref.WeakKeyDictionary[nn.Module, tuple[Any, Any]]" = weakref.WeakKeyDictionary()

    # -- construction ---------------------------------------------------------------------------------
    def build(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None, **policy_kwargs: Any) -> nn.Module:
        """A fresh, randomly initialised policy for the dataset's features, with new processors."""
        require_package("lerobot", "lerobot")
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        cfg = make_config(self.policy_type, dataset_meta, overrides)
        policy = get_policy_class(cfg.type)(config=cfg, **policy_kwargs)
        policy.to(cfg.device)
        pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_meta.stats)
        self._processors[policy] = (pre, post)
        return policy

    def load(self, path: str, dataset_meta: Any | None = None, **kwargs: Any) -> nn.Module:
        """Load ``path`` (local folder or hub id) the way LeRobot users do: ``from_pretrained`` + processors.

        When the checkpoint has no saved processors (e.g. a base model), they are made from its config and
        the fine-tuning dataset's statistics.
        """
        require_package("lerobot", "lerobot")
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        cfg = PreTrainedConfig.from_pretrained(path)
        for k, v in kwargs.pop("config_overrides", {}).items():
            setattr(cfg, k, v)
        if dataset_meta is not None:
            set_dataset_features(cfg, dataset_meta)
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg, **kwargs)
        try:
            pre, post = make_pre_post_processors(cfg, pretrained_path=path)
        except (FileNotFoundError, OSError, ValueError):
            stats = dataset_meta.stats if dataset_meta is not None else None
            pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
        self._processors[policy] = (pre, post)
        return policy

    def processors(self, policy: nn.Module) -> tuple[Any, Any]:
        try:
            return self._processors[policy]
        except KeyError as e:
            raise RuntimeError("this policy was not built or loaded through its afp adapter (no processors known)") from e

    # -- data -----------------------------------------------------------------------------------------
    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        """Which neighbouring frames the policy's training batch needs (action chunks, history)."""
        from lerobot.datasets.factory import resolve_delta_timestamps

        delta = resolve_delta_timestamps(policy.config, dataset_meta)
        if delta:
            delta = {k: v for k, v in delta.items() if not is_mask_key(k)}
        return delta or None

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        """The policy's own preprocessing (normalisation, tokenisation, device placement)."""
        pre, _ = self.processors(policy)
        batch = {k: v for k, v in batch.items() if not is_mask_key(k)}
        return pre(batch)

    # -- saving ---------------------------------------------------------------------------------------
    def save(self, policy: nn.Module, path: str | Path) -> None:
        """LeRobot's native layout: config + weights + processors, loadable without afp."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        policy.save_pretrained(path)
        pre, post = self.processors(policy)
        pre.save_pretrained(path)
        post.save_pretrained(path)


def load_native_policy(path: str | Path, device: str = "cpu") -> tuple[nn.Module, Any, Any]:
    """Load a policy saved by :meth:`LeRobotPolicyIO.save` with LeRobot alone (what inference does)."""
    require_package("lerobot", "lerobot")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    policy.eval()
    return policy, pre, post


def to_device(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
