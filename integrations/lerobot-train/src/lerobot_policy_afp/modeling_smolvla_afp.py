"""``SmolVLAAFPPolicy``: SmolVLA whose training forward adds ``afp_lam * L_AFP`` (weighted, no PCGrad)."""

from __future__ import annotations

from typing import Any

from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from lerobot_policy_afp.afp_fields import afp_forward
from lerobot_policy_afp.configuration_smolvla_afp import SmolVLAAFPConfig


class SmolVLAAFPPolicy(SmolVLAPolicy):
    config_class = SmolVLAAFPConfig
    name = "smolvla_afp"
    afp_adapter = "smolvla"  # the afp adapter that reads its attention

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        return afp_forward(self, self.afp_adapter, super().forward, batch, *args, **kwargs)
