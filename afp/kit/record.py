"""What an attention capture records: one a-bar per counted layer, and (on request) a float64 reference.

Every capture in afp goes through :class:`AttentionRecord`, so every adapter reduces attention the same way
and the contract suite (:mod:`afp.testing`) can check each one against an independent float64 computation
from the full attention probabilities:

- :meth:`AttentionRecord.add_probs` takes a layer's softmax output ``[B, H, Lq, Lk]`` (eager attention) and
  the action query rows; the fast path is slices and means only (:func:`afp.kit.reduce.reduce_action_rows`).
- :meth:`AttentionRecord.add_qk` takes the layer's queries and keys (fused attention: SDPA, flash, flex) and
  reads just the selected rows, through the host's kind of kernel (``kernel="sdpa"`` or ``"flex"``) or the
  plain row probe (``kernel="probe"``, :mod:`afp.kit.probe`).
- :meth:`AttentionRecord.add` takes an a-bar the adapter reduced itself (no reference is possible then).

With ``reference=True`` each call also keeps ``mean over heads and rows of P64[rows][:, key_indices]``,
computed in float64 with plain indexing by :meth:`afp.protocol.TokenGrid.key_indices` (not the fast path's
slices), which is what the contract suite compares against.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from afp.kit.probe import KERNELS, flex_probe_attention, in_backward, probe_attention, sdpa_probe_attention
from afp.kit.reduce import check_key_length, reduce_action_rows, view_column_slices
from afp.protocol import TokenGrid

__all__ = ["AttentionRecord"]

Rows = slice | torch.Tensor | Sequence[int]


class AttentionRecord:
    """Per-layer a-bar ``[B, N_img]`` in call order; ``attention`` is their mean, ``layer_attention`` the stack."""

    def __init__(self, grid: TokenGrid, *, reference: bool = False) -> None:
        self.grid = grid
        self.reference = reference
        self.layers: list[torch.Tensor] = []
        self.layer_ids: list[int] = []
        self._refs: list[torch.Tensor | None] = []
        self._columns = view_column_slices(grid)

    # -- recording --------------------------------------------------------------------------------------
    def add(self, attention: torch.Tensor, layer_id: int | None = None, *, ref: torch.Tensor | None = None) -> None:
        """Record one layer's a-bar. Calls made during a backward pass (checkpoint recomputes) are ignored."""
        if in_backward():
            return
        if attention.dim() != 2 or attention.shape[1] != self.grid.n_tokens:
            raise ValueError(
                f"layer a-bar must be [B, {self.grid.n_tokens}] for this grid, got {tuple(attention.shape)}"
            )
        self.layers.append(attention)
        self.layer_ids.append(len(self.layer_ids) if layer_id is None else int(layer_id))
        self._refs.append(ref)

    def add_probs(self, probs: torch.Tensor, rows: Rows, layer_id: int | None = None, *, where: str = "") -> None:
        """Record a layer from its attention probabilities ``[B, H, Lq, Lk]`` and the query ``rows`` to average."""
        if in_backward():
            return
        check_key_length(probs.shape[-1], self.grid, where or f"layer {layer_id}")
        if isinstance(rows, slice):
            att = reduce_action_rows(probs, rows, self._columns)
        else:
            idx = torch.as_tensor(list(rows) if not isinstance(rows, torch.Tensor) else rows, device=probs.device)
            att = reduce_action_rows(probs.index_select(2, idx.long()), slice(None), self._columns)
        ref = None
        if self.reference:
            p = probs.detach().to(torch.float64)
            p = p[:, :, rows] if isinstance(rows, slice) else p.index_select(2, torch.as_tensor(rows).long().to(p.device))
            ref = p[..., self.grid.key_indices().to(p.device)].mean(dim=(1, 2))
        self.add(att, layer_id, ref=ref)

    def add_qk(
        self,
        q: torch.Tensor,
        k: torch.Tensor,
        rows: torch.Tensor | Sequence[int] | None,
        layer_id: int | None = None,
        *,
        mask: torch.Tensor | None = None,
        scale: float | None = None,
        rows_already_selected: bool = False,
        kernel: str = "probe",
    ) -> None:
        """Record a layer from queries ``[B, H, Lq, d]`` and keys ``[B, Hk, Lk, d]`` (SDPA conventions).

        ``kernel="probe"`` recomputes the selected rows' scores (:func:`probe_attention`); ``kernel="sdpa"``
        reads them through the fused SDPA kernel with the values trick (:func:`sdpa_probe_attention`), for
        hosts that run SDPA; ``kernel="flex"`` from flex attention's log-sum-exp (:func:`flex_probe_attention`),
        for hosts that run flex attention. All three give the same rows (the tests hold them to 1e-6 in float32).
        """
        if in_backward():
            return
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        check_key_length(k.shape[-2], self.grid, f"layer {layer_id}")
        fn = {"probe": probe_attention, "sdpa": sdpa_probe_attention, "flex": flex_probe_attention}[kernel]
        res = fn(q, k, rows, self.grid.key_indices(), mask=mask, scale=scale, rows_already_selected=rows_already_selected)
        ref = None
        if self.reference:
            ref = _reference_qk(q, k, rows, self.grid, mask, scale, rows_already_selected)
        self.add(res.attention, layer_id, ref=ref)

    # -- results ----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.layers)

    def clear(self) -> None:
        self.layers.clear()
        self.layer_ids.clear()
        self._refs.clear()

    @property
    def layer_attention(self) -> torch.Tensor:
        """``[n_layers, B, N_img]``; raises when nothing was recorded (a wrong grid or hook must fail loudly)."""
        if not self.layers:
            raise RuntimeError("no attention was recorded: the captured layers did not run during this forward pass")
        return torch.stack(self.layers)

    @property
    def attention(self) -> torch.Tensor:
        """a-bar ``[B, N_img]``: the mean over the recorded layers."""
        return self.layer_attention.mean(dim=0)

    def reference_attention(self) -> torch.Tensor:
        """The float64 reference a-bar (mean over layers), available with ``reference=True``."""
        if not self.reference:
            raise RuntimeError("this record was made without reference=True")
        if not self._refs or any(r is None for r in self._refs):
            raise RuntimeError("a layer was recorded with add() and no reference; use add_probs or add_qk")
        return torch.stack([r for r in self._refs if r is not None]).mean(dim=0)


def _reference_qk(
    q: torch.Tensor, k: torch.Tensor, rows: torch.Tensor | Sequence[int] | None, grid: TokenGrid,
    mask: torch.Tensor | None, scale: float | None, rows_already_selected: bool,
) -> torch.Tensor:
    """Full float64 softmax over every key, then the selected rows and image columns (an independent path)."""
    q64 = q.detach().to(torch.float64)
    k64 = k.detach().to(torch.float64).repeat_interleave(q.shape[1] // k.shape[1], dim=1)
    s = (q64 @ k64.transpose(-1, -2)) * (1.0 / math.sqrt(q.shape[-1]) if scale is None else float(scale))
    if mask is not None:
        m = mask.detach()
        while m.dim() < 4:
            m = m.unsqueeze(0)
        if m.dtype == torch.bool:
            keep = m
        else:
            keep = m > torch.finfo(m.dtype).min / 2
            s = s + torch.where(keep, m.to(torch.float64), torch.zeros((), dtype=torch.float64, device=m.device))
        keep = torch.broadcast_to(keep, s.shape[:2] + (keep.shape[-2], s.shape[-1]))
        if keep.shape[-2] != s.shape[-2]:  # mask holds only the selected rows while q holds all of them
            full = torch.zeros(s.shape, dtype=torch.bool, device=s.device)
            r = torch.as_tensor(rows, device=s.device).long()
            full[:, :, r] = keep
            keep = full
        s = s.masked_fill(~torch.broadcast_to(keep, s.shape), float("-inf"))
    else:
        keep = None
    b = q.shape[0]
    if rows_already_selected or rows is None:
        sel = s
        keep_sel = keep
    else:
        r = torch.as_tensor(rows, device=s.device).long()
        if r.dim() == 1:
            sel = s[:, :, r]
            keep_sel = None if keep is None else torch.broadcast_to(keep, s.shape)[:, :, r]
        else:
            bi = torch.arange(b, device=s.device)[:, None]
            sel = s.permute(0, 2, 1, 3)[bi, r].permute(0, 2, 1, 3)
            keep_sel = None if keep is None else torch.broadcast_to(keep, s.shape).permute(0, 2, 1, 3)[bi, r].permute(0, 2, 1, 3)
    if keep_sel is None:
        p = torch.softmax(sel, dim=-1)
        valid = torch.ones(sel.shape[0], sel.shape[2], dtype=torch.bool, device=s.device)
    else:
        ok = torch.broadcast_to(keep_sel, sel.shape).any(dim=-1)  # [B, H, R]
        p = torch.softmax(torch.where(ok[..., None], sel, torch.zeros((), dtype=sel.dtype, device=sel.device)), dim=-1)
        p = p * ok[..., None]
        valid = ok.all(dim=1)
    img = p[..., grid.key_indices().to(p.device)]  # [B, H, R, N]
    w = valid.to(torch.float64)
    return torch.einsum("bhrn,br->bn", img, w) / (img.shape[1] * w.sum(1).clamp(min=1.0))[:, None]
