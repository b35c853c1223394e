"""First-party adapters. They register through the same ``register_adapters`` hook as any plugin.

Factories are ``"module:attr"`` strings so listing adapters imports nothing heavy; each adapter module
imports its policy library inside functions.
"""

from __future__ import annotations

from typing import Any, Callable

from afp.kit import hookimpl

BUILTIN_ADAPTERS: list[dict[str, Any]] = [
    {"name": "act", "factory": "afp_adapters.act.adapter:ACTAdapter", "extra": "lerobot", "aliases": ("lerobot-act",),
     "description": "LeRobot ACT: decoder action queries cross-attending to ResNet image tokens (the demo's policy)"},
    {"name": "openvla", "factory": "afp_adapters.openvla.adapter:OpenVLAAdapter", "extra": "openvla",
     "description": "OpenVLA (openvla-7b layout, afp's native model: timm ViTs + transformers Llama) with PEFT LoRA: "
                    "action-token rows over 16x16 image tokens per camera, read by the attention probe "
                    "(--pretrained DIR, or policy.tiny=true for the offline tiny build)"},
    {"name": "fastwam", "factory": "afp_adapters.fastwam.adapter:FastWAMAdapter", "extra": "lerobot",
     "description": "LeRobot FastWAM (Wan2.2 video expert + action expert, MoT): action rows over the first "
                    "latent frame's tokens at MoTLayer._mixed_attention (tiny offline build: policy.tiny=true)"},
    {"name": "motus", "factory": "afp_adapters.motus.adapter:MotusAdapter", "extra": "motus",
     "description": "Motus MoT (video | action | understanding experts, flash attention): probe of action rows "
                    "over the first latent frame, cameras packed as sub-rectangles (policy.motus_root for real Motus, "
                    "policy.tiny=true for the tiny build)"},
    {"name": "smolvla", "factory": "afp_adapters.smolvla.adapter:SmolVLAAdapter", "extra": "lerobot",
     "description": "LeRobot SmolVLA: action-expert attention over each camera's 8x8 image tokens (tiny offline build: policy.tiny=true)"},
    {"name": "pi05", "factory": "afp_adapters.pi05.adapter:PI05Adapter", "extra": "lerobot",
     "description": "LeRobot pi0.5: action-token attention over each camera's 16x16 image tokens (tiny offline build: policy.tiny=true)"},
]


@hookimpl
def register_adapters(register: Callable[..., Any]) -> None:
    """Register every first-party adapter. They all ship with afp: a missing module is a bug, not a case to skip."""
    for entry in BUILTIN_ADAPTERS:
        register(entry["name"], entry["factory"], extra=entry.get("extra"), description=entry.get("description"),
                 aliases=entry.get("aliases", ()))
