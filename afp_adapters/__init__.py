"""First-party adapters. They register through the same ``register_adapters`` hook as any plugin.

Factories are ``"module:attr"`` strings so listing adapters imports nothing heavy; each adapter module
imports its policy library inside functions.
"""

from __future__ import annotations

from typing import Any, Callable

from afp.hookspecs import hookimpl

BUILTIN_ADAPTERS: list[dict[str, Any]] = []


@hookimpl
def register_adapters(register: Callable[..., Any]) -> None:
    """Register every first-party adapter whose module ships with this afp."""
    import importlib.util

    for entry in BUILTIN_ADAPTERS:
        module = entry["factory"].split(":")[0]
        if importlib.util.find_spec(module) is None:
            continue
        register(entry["name"], entry["factory"], extra=entry.get("extra"), description=entry.get("description"),
                 aliases=entry.get("aliases", ()))
