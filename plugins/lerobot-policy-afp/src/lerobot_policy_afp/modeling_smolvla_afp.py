"""``SmolVLAAFPPolicy``: SmolVLA whose training forward adds ``afp_lam * L_AFP`` (weighted, no PCGrad)."""

from __future__ import annotations

from typing import Any

from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from afp_adapters.smolvla.adapter import SmolVLAAdapter
from lerobot_policy_afp._afp_fields import afp_forward
from lerobot_policy_afp.configuration_smolvla_afp import SmolVLAAFPConfig

_ADAPTER = SmolVLAAdapter()


class SmolVLAAFPPolicy(SmolVLAPolicy):
    config_class = SmolVLAAFPConfig
    name = "smolvla_afp"

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        return afp_forward(self, _ADAPTER, super().forward, batch, *args, **kwargs)
