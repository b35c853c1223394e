"""afp plugin: the ``act`` adapter for LeRobot's ACT policy.

This module is what the ``afp`` entry point loads; it must stay import-light, so the adapter class is
registered as a ``"module:attr"`` string and lerobot is imported only when the adapter is built.
"""

from __future__ import annotations

from typing import Any, Callable

from afp.hookspecs import hookimpl

__version__ = "0.1.0"


@hookimpl
def register_adapters(register: Callable[..., Any]) -> None:
    register(
        "act",
        "afp_adapter_act.adapter:ACTAdapter",
        extra="lerobot",
        description="LeRobot ACT: decoder action queries cross-attending to ResNet image tokens",
        aliases=("lerobot-act",),
    )
