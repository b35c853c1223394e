"""``SmolVLAAFPPolicy``: SmolVLA whose training forward adds ``afp_lam * L_AFP`` (one-sided PCGrad or weighted)."""

from __future__ import annotations

from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from lerobot_policy_afp.afp_fields import AFPForward
from lerobot_policy_afp.configuration_smolvla_afp import SmolVLAAFPConfig


class SmolVLAAFPPolicy(AFPForward, SmolVLAPolicy):
    config_class = SmolVLAAFPConfig
    name = "smolvla_afp"
    afp_adapter = "smolvla"  # the afp adapter that reads its attention
