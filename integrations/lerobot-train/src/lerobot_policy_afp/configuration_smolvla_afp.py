"""``smolvla_afp``: SmolVLA's config plus the AFP loss options."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from lerobot_policy_afp.afp_fields import AFPOptions


@PreTrainedConfig.register_subclass("smolvla_afp")
@dataclass
class SmolVLAAFPConfig(AFPOptions, SmolVLAConfig):
    """SmolVLAConfig plus the AFP fields (``afp_mode``, ``afp_lam``, ``afp_reduction``, ``afp_per_layer``, ``afp_eps``,
    ``afp_detach_normaliser``)."""
