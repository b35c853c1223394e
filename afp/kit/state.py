"""Per-policy state an adapter owns, keyed weakly by the policy (never set as attributes on the policy)."""

from __future__ import annotations

import weakref
from typing import Callable, Generic, TypeVar

from torch import nn

__all__ = ["PolicyStates", "unwrap_policy"]

T = TypeVar("T")


class PolicyStates(Generic[T]):
    """A weak map ``policy -> state``: the adapter keeps its tokenizer, settings or processors here.

    Keys are the unwrapped modules (:func:`unwrap_policy`), so a policy wrapped for DDP, FSDP or
    ``torch.compile`` finds the state its adapter stored when it built or loaded it.
    """

    def __init__(self, what: str = "state") -> None:
        self.what = what
        self._map: "weakref.WeakKeyDictionary[nn.Module, T]" = weakref.WeakKeyDictionary()

    def set(self, policy: nn.Module, state: T) -> None:
        self._map[unwrap_policy(policy)] = state

    def get(self, policy: nn.Module, default: Callable[[], T] | None = None) -> T:
        key = unwrap_policy(policy)
        if key not in self._map:
            if default is not None:
                self._map[key] = default()
            else:
                raise RuntimeError(
                    f"this policy was not built or loaded through its afp adapter (no {self.what} known for "
                    f"{type(key).__name__}); build it with adapter.build_policy or adapter.load_policy"
                )
        return self._map[key]

    def __contains__(self, policy: nn.Module) -> bool:
        return unwrap_policy(policy) in self._map


def unwrap_policy(module: nn.Module) -> nn.Module:
    """The policy under DDP / DataParallel (``.module``) and ``torch.compile`` (``._orig_mod``) wrappers.

    FSDP2's ``fully_shard`` changes the module in place (no wrapper), so it needs nothing here.
    """
    from torch.nn.parallel import DataParallel, DistributedDataParallel

    seen = 0
    while seen < 8:
        seen += 1
        if isinstance(module, (DistributedDataParallel, DataParallel)):
            module = module.module
        elif hasattr(module, "_orig_mod") and isinstance(getattr(module, "_orig_mod"), nn.Module):
            module = module._orig_mod
        else:
            break
    return module
