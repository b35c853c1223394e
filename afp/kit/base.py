"""``AdapterBase``: the protocol's shared behaviour, so an adapter writes only what is policy-specific.

An adapter that subclasses it implements ``token_grid``, ``attention_capture`` and ``describe`` (plus
building/loading); ``forward`` is then "run the policy's own loss inside the capture", identical for
every adapter, and the action loss is bit-identical with capture on and off (the contract suite checks it).
Subclassing is optional: the protocol is structural, and protocol-v1 adapters that implement ``forward``
themselves keep working through :func:`afp.protocol.adapter_info` and the trainer.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, ContextManager, Iterator, Mapping

import torch
from torch import nn

from afp.kit.record import AttentionRecord
from afp.kit.state import unwrap_policy
from afp.protocol import PROTOCOL_VERSION, AdapterInfo, AdapterOutput, TokenGrid, check_attention

__all__ = ["AdapterBase", "recording", "plain_info", "batch_size_of"]


class AdapterBase:
    """Default protocol-v2 behaviour on top of four adapter-specific methods (see module docstring)."""

    name: str = ""
    protocol_version: int = PROTOCOL_VERSION

    # -- adapter-specific --------------------------------------------------------------------------------
    def token_grid(self, policy: nn.Module, batch: Mapping[str, Any]) -> TokenGrid:
        raise NotImplementedError

    def attention_capture(
        self, policy: nn.Module, batch: Mapping[str, Any], *, reference: bool = False
    ) -> ContextManager[AttentionRecord]:
        raise NotImplementedError(f"adapter {self.name!r} does not implement attention_capture")

    def describe(self, policy: nn.Module | None = None) -> AdapterInfo:
        raise NotImplementedError

    def tiny_case(self, workdir: Any) -> Any:
        """An offline tiny build and one batch (:class:`afp.kit.toy.TinyCase`) for the contract suite."""
        from afp.kit.toy import toy_case

        return toy_case(self, workdir, {"tiny": True})

    def saved_state(self, policy: nn.Module) -> Mapping[str, torch.Tensor]:
        """The state a reload of ``save_policy``'s folder must hold (the contract's ``save_reload`` compares).

        The policy's own ``state_dict`` by default; an adapter whose save transforms the weights (OpenVLA
        merges LoRA when it loads a LoRA folder) returns what its loader gives back.
        """
        return unwrap_policy(policy).state_dict()

    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """The policy's own training loss, ``(loss, info)``; LeRobot policies' ``forward`` already is this."""
        return policy.forward(dict(batch))

    # -- shared -------------------------------------------------------------------------------------------
    def trainable_parameters(self, policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
        """The policy's own ``requires_grad`` flags (its freezing options decide)."""
        return [(n, p) for n, p in unwrap_policy(policy).named_parameters() if p.requires_grad]

    def forward(self, policy: nn.Module, batch: Mapping[str, Any], *, capture: bool = True) -> AdapterOutput:
        """One training pass: the policy's own loss, with a-bar recorded when ``capture`` is on."""
        inner = unwrap_policy(policy)
        grid = self.token_grid(inner, batch)
        if not capture:
            loss, info = self.policy_loss(policy, batch)
            return AdapterOutput(action_loss=loss, attention=None, grid=grid, info=plain_info(info))
        with self.attention_capture(inner, batch) as rec:
            loss, info = self.policy_loss(policy, batch)
        layer_attention = rec.layer_attention
        attention = layer_attention.mean(dim=0)
        check_attention(attention, rec.grid, batch_size=batch_size_of(batch))
        out = plain_info(info)
        out["afp_layers"] = float(len(rec))
        return AdapterOutput(action_loss=loss, attention=attention, grid=rec.grid, layer_attention=layer_attention,
                             info=out)


@contextlib.contextmanager
def recording(
    grid: TokenGrid, reference: bool, *installers: ContextManager[Any] | Callable[[AttentionRecord], ContextManager[Any]]
) -> Iterator[AttentionRecord]:
    """A fresh :class:`AttentionRecord` with hooks/patches installed for the block; all removed on exit.

    Each installer is a context manager, or a callable that receives the record and returns one (for hooks
    that must write into the record). They are entered in order and exited in reverse, also on error.
    """
    rec = AttentionRecord(grid, reference=reference)
    with contextlib.ExitStack() as stack:
        for item in installers:
            stack.enter_context(item(rec) if callable(item) and not hasattr(item, "__enter__") else item)
        yield rec


def batch_size_of(batch: Mapping[str, Any]) -> int | None:
    """The batch size, read from the action tensor (None where the batch has none)."""
    a = batch.get("action")
    return int(a.shape[0]) if isinstance(a, torch.Tensor) else None


def plain_info(info: Mapping[str, Any] | None) -> dict[str, float]:
    """Only the plain numbers of a policy's ``info`` dict (ready for JSON logs)."""
    out: dict[str, float] = {}
    for k, v in (info or {}).items():
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[k] = float(v)
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[k] = float(v.detach())
    return out
