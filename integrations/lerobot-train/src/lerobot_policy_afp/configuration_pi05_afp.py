"""``pi05_afp``: pi0.5's config plus the AFP loss options."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_policy_afp.afp_fields import AFPOptions


@PreTrainedConfig.register_subclass("pi05_afp")
@dataclass
class PI05AFPConfig(AFPOptions, PI05Config):
    """PI05Config plus the AFP fields (``afp_mode``, ``afp_lam``, ``afp_reduction``, ``afp_per_layer``, ``afp_eps``,
    ``afp_detach_normaliser``)."""
