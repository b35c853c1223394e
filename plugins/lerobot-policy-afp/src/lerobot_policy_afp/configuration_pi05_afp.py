"""``pi05_afp``: pi0.5's config plus the AFP loss options."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from lerobot_policy_afp._afp_fields import drop_mask_features


@PreTrainedConfig.register_subclass("pi05_afp")
@dataclass
class PI05AFPConfig(PI05Config):
    afp_lam: float = 0.1  # weight of L_AFP in the returned loss
    afp_reduction: str = "sum"  # "sum" (paper) or "mean" (reference code)
    afp_per_layer: bool = False
    afp_eps: float = 0.01  # samples whose pooled mask sums below eps are left out

    def validate_features(self) -> None:
        drop_mask_features(self.input_features)
        super().validate_features()
