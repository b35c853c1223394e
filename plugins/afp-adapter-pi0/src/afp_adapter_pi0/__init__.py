"""afp plugin: the ``pi0`` adapter for LeRobot's pi0 policy (a worked third-party example on afp's public kit).

This module is what the ``afp`` entry point loads, so it stays import-light: the adapter is registered
as a ``"module:attr"`` string and torch / lerobot are imported only when the adapter is built.
"""

from __future__ import annotations

from typing import Any, Callable

import pluggy

__version__ = "0.1.0"

# afp's hooks are pluggy hooks of project "afp"; a marker of that project is all a plugin needs.
hookimpl = pluggy.HookimplMarker("afp")


@hookimpl
def register_adapters(register: Callable[..., Any]) -> None:
    register(
        "pi0",
        "afp_adapter_pi0.adapter:PI0Adapter",
        extra="lerobot",
        description="LeRobot pi0: action-token attention over each camera's SigLIP tokens, joint VLM+expert "
                    "layers (third-party example plugin; tiny offline build: policy.tiny=true)",
    )
