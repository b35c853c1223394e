"""``PI05AFPPolicy``: pi0.5 whose training forward adds ``afp_lam * L_AFP`` (weighted, no PCGrad)."""

from __future__ import annotations

from typing import Any

from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from afp_adapters.pi05.adapter import PI05Adapter
from lerobot_policy_afp._afp_fields import afp_forward
from lerobot_policy_afp.configuration_pi05_afp import PI05AFPConfig

_ADAPTER = PI05Adapter()


class PI05AFPPolicy(PI05Policy):
    config_class = PI05AFPConfig
    name = "pi05_afp"

    def forward(self, batch: dict[str, Any], *args: Any, **kwargs: Any) -> Any:
        return afp_forward(self, _ADAPTER, super().forward, batch, *args, **kwargs)
