"""Hooks and instance patches that never outlive their ``with`` block, even when the forward raises.

Capture must leave the policy exactly as it found it: every hook handle is removed and every shadowing
instance attribute deleted on exit, whatever happened inside. Nothing global (no class, no module
function) is ever patched, so other instances of the same policy class are untouched.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, ContextManager, Iterable, Iterator

from torch import nn

__all__ = ["forward_pre_hooks", "forward_hooks", "patched_attributes"]


@contextlib.contextmanager
def _registered(modules: Iterable[nn.Module], register: Callable[[nn.Module], Any]) -> Iterator[None]:
    """``register(m)`` on every module (it returns a removable handle); every handle is removed on exit."""
    handles = []
    try:
        for m in modules:
            handles.append(register(m))
        yield
    finally:
        for h in handles:
            h.remove()


def forward_pre_hooks(
    modules: Iterable[nn.Module], hook: Callable[..., Any], *, with_kwargs: bool = True
) -> ContextManager[None]:
    """Register ``hook`` as a forward pre-hook on every module for the block's duration."""
    return _registered(modules, lambda m: m.register_forward_pre_hook(hook, with_kwargs=with_kwargs))


def forward_hooks(
    modules: Iterable[nn.Module], hook: Callable[..., Any], *, with_kwargs: bool = False
) -> ContextManager[None]:
    """Register ``hook`` as a forward hook on every module for the block's duration."""
    return _registered(modules, lambda m: m.register_forward_hook(hook, with_kwargs=with_kwargs))


@contextlib.contextmanager
def patched_attributes(obj: Any, what: str = "capture", **attrs: Any) -> Iterator[None]:
    """Shadow methods/attributes on one *instance* (its ``__dict__``) and delete them on exit.

    Refuses to nest (a second capture on the same object would silently double-count layers).
    """
    d = obj.__dict__
    clash = [name for name in attrs if name in d]
    if clash:
        raise RuntimeError(f"{what} is already active on this {type(obj).__name__} (instance attributes {clash} are set)")
    try:
        for name, value in attrs.items():
            d[name] = value
        yield
    finally:
        for name in attrs:
            d.pop(name, None)
