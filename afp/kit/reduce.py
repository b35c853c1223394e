"""Shared pieces of attention capture for adapters that read eager attention probabilities.

The reduction from a layer's probabilities ``[B, H, Lq, Lk]`` to a-bar ``[B, N_img]`` is done the moment
the probabilities exist, with slicing and ``mean`` only. Those ops save no tensors for backward, so the
capture keeps nothing alive beyond what the eager softmax already saved (its output, needed by the
``probs @ V`` backward), and a gradient-checkpointing recompute that runs without the capture saves the
very same tensors as the forward that ran with it.
"""

from __future__ import annotations

from typing import Iterable

import torch

from afp.protocol import TokenGrid


def view_column_slices(grid: TokenGrid) -> list[tuple[slice, ...]]:
    """Per view, the key-column index as slices (one per token row of the view, merged when contiguous)."""
    out: list[tuple[slice, ...]] = []
    for v in grid.views:
        stride = v.row_stride or v.cols
        if stride == v.cols:
            out.append((slice(v.offset, v.offset + v.n_tokens),))
        else:
            out.append(tuple(slice(v.offset + r * stride, v.offset + r * stride + v.cols) for r in range(v.rows)))
    return out


def reduce_action_rows(probs: torch.Tensor, rows: slice, columns: list[tuple[slice, ...]]) -> torch.Tensor:
    """Mean over heads and the ``rows`` query positions of ``probs[..., image columns]`` -> ``[B, N_img]`` float32.

    ``probs`` is ``[B, H, Lq, Lk]``. Slices and means only: nothing extra is saved for backward.
    """
    sel = probs[:, :, rows]
    parts = [sel[..., cs].to(torch.float32).mean(dim=(1, 2)) for view in columns for cs in view]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)


def max_key_index(grid: TokenGrid) -> int:
    return int(grid.key_indices().max())


def check_key_length(key_len: int, grid: TokenGrid, where: str) -> None:
    """The grid must fit inside the attention's key sequence (a wrong grid must fail loudly, not misread)."""
    need = max_key_index(grid) + 1
    if key_len < need:
        raise RuntimeError(
            f"{where}: the attention has {key_len} keys but the TokenGrid needs at least {need} "
            f"({', '.join(f'{v.camera} at {v.offset}+{v.n_tokens}' for v in grid.views)}); the grid does not "
            "match this batch"
        )


def requires_grad_any(params: Iterable[torch.nn.Parameter]) -> bool:
    return any(p.requires_grad for p in params)
