"""``PI05AFPPolicy``: pi0.5 whose training forward adds ``afp_lam * L_AFP`` (one-sided PCGrad or weighted)."""

from __future__ import annotations

from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from lerobot_policy_afp.afp_fields import AFPForward
from lerobot_policy_afp.configuration_pi05_afp import PI05AFPConfig


class PI05AFPPolicy(AFPForward, PI05Policy):
    config_class = PI05AFPConfig
    name = "pi05_afp"
    afp_adapter = "pi05"  # the afp adapter that reads its attention
