"""The one hook an afp plugin implements. Only specs live here."""

from __future__ import annotations

from typing import Any, Callable

import pluggy

hookspec = pluggy.HookspecMarker("afp")
hookimpl = pluggy.HookimplMarker("afp")


@hookspec
def register_adapters(register: Callable[..., Any]) -> None:
    """Register policy adapters: ``register(name, factory, *, extra=None, description=None, aliases=())``."""
