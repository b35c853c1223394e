"""Attention probabilities for a few query rows, from a layer's query and key tensors.

Fused attention kernels (SDPA, flash attention) return no weights, and asking a model for eager weights
materialises every layer's full ``L x L`` matrix, most of which AFP never reads. AFP only needs the rows
of the queries that decide the action (action tokens, or the tokens just before them) restricted to the
image-key columns. This module recomputes exactly those rows,

    P[b, h, r, :] = softmax(q[b, h, rows[r]] . k[b, h', :]^T * scale + mask[b, h, rows[r], :]),

with the softmax normaliser taken over *all* keys (so the values equal the rows of the full eager
softmax), then averages over heads and rows and keeps the image columns. Memory is
``O(B x H x rows x L)`` per layer instead of ``O(B x H x L x L)``, and the result keeps its graph, so the
AFP loss back-propagates into the q and k projections.

Conventions (those of ``torch.nn.functional.scaled_dot_product_attention``):

- ``q`` is ``[B, H, Lq, d]``, ``k`` is ``[B, Hk, Lk, d]`` with ``H % Hk == 0`` (grouped-query attention:
  query head ``h`` reads key head ``h // (H // Hk)``, as ``repeat_kv``/``repeat_interleave`` do).
- A boolean mask is True where attention is *allowed*; a float mask is *added* to the scores. Entries
  that are ``-inf`` or at most half the dtype's most negative value (HuggingFace uses ``finfo.min``) count
  as masked. Any mask broadcastable to ``[B, H, Lq, Lk]`` works.
- A query row whose keys are all masked has no attention distribution. It is left out of the row
  average (not counted as zeros), and a sample whose selected rows are all fully masked gets an all-zero
  result, which :func:`afp.grounding.afp_loss` counts as "zero attention" and leaves out. No NaN is
  produced in the values or the gradients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

__all__ = [
    "ProbeResult",
    "probe_attention",
    "probe_attention_rows",
    "causal_row_mask",
    "in_backward",
    "outside_checkpoint",
    "check_capture_has_grad",
    "sdpa_probe_attention",
    "flex_probe_attention",
    "KERNELS",
]

#: The kernels :meth:`afp.kit.AttentionRecord.add_qk` can read a layer's rows with.
KERNELS = ("probe", "sdpa", "flex")


def _as_index(x: torch.Tensor | Sequence[int], name: str, device: torch.device) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(list(x), dtype=torch.long)
    if x.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise TypeError(f"{name} must hold integer positions, got dtype {x.dtype}")
    return x.to(device=device, dtype=torch.long)


def _check_qk(q: torch.Tensor, k: torch.Tensor) -> tuple[int, int, int, int, int, int]:
    if q.dim() != 4 or k.dim() != 4:
        raise ValueError(
            f"q must be [B, H, Lq, d] and k [B, Hk, Lk, d]; got q {tuple(q.shape)} and k {tuple(k.shape)}"
        )
    b, h, lq, d = q.shape
    bk, hk, lk, dk = k.shape
    if bk != b:
        raise ValueError(f"q and k disagree on the batch size: {b} vs {bk}")
    if dk != d:
        raise ValueError(f"q and k disagree on the head dimension: {d} vs {dk}")
    if hk <= 0 or h % hk != 0:
        raise ValueError(f"query heads ({h}) must be a multiple of key heads ({hk}) for grouped-query attention")
    return b, h, lq, d, hk, lk


def _gather_rows(x: torch.Tensor, rows: torch.Tensor, dim: int) -> torch.Tensor:
    """Select query rows along ``dim`` (= -2 of a [B, H, L, *] tensor): ``rows`` is [R] or [B, R]."""
    if rows.dim() == 1:
        return x.index_select(dim, rows)
    # Per-sample rows [B, R]: gather along the row dimension, broadcasting over heads and the last dim.
    b = rows.shape[0]
    if x.shape[0] == 1 and b > 1:
        x = x.expand(b, *x.shape[1:])
    idx = rows.view(b, 1, rows.shape[1], 1).expand(b, x.shape[1], rows.shape[1], x.shape[-1])
    return x.gather(dim, idx)


def _mask_rows(
    mask: torch.Tensor, rows: torch.Tensor | None, b: int, h: int, lq: int, lk: int, n_rows: int
) -> torch.Tensor:
    """The selected query rows of a mask broadcastable to [B, H, Lq, Lk], as [B or 1, H or 1, R, Lk].

    ``rows=None`` means the mask's rows are already the selected ones (or a single broadcast row).
    """
    while mask.dim() < 4:
        mask = mask.unsqueeze(0)
    if mask.dim() != 4:
        raise ValueError(f"attention mask must broadcast to [B, H, Lq, Lk], got shape {tuple(mask.shape)}")
    mb, mh, mq, mk = mask.shape
    if mb not in (1, b) or mh not in (1, h) or mq not in (1, lq) or mk not in (1, lk):
        raise ValueError(
            f"attention mask of shape {tuple(mask.shape)} does not broadcast to [B={b}, H={h}, Lq={lq}, Lk={lk}]"
        )
    if mk == 1:
        mask = mask.expand(mb, mh, mq, lk)
    if rows is None or mq == 1:
        return mask.expand(mb, mh, n_rows, lk) if mq == 1 else mask
    return _gather_rows(mask, rows, dim=2)


def _keep_and_bias(mask: torch.Tensor | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Split a mask into (allowed bool, additive bias or None)."""
    if mask is None:
        return None, None
    if mask.dtype == torch.bool:
        return mask, None
    if not mask.is_floating_point():
        raise TypeError(f"attention mask must be bool (True = attend) or float (added to scores), got {mask.dtype}")
    threshold = torch.finfo(mask.dtype).min / 2
    keep = mask > threshold  # -inf and finfo.min-style entries are masked; NaN counts as masked too
    return keep, mask


@dataclass
class ProbeResult:
    """What one probe call gives: a-bar for one layer and the bookkeeping behind it.

    - ``attention``: ``[B, N_img]`` mean over heads and valid rows of the probabilities on the image keys.
    - ``valid_rows``: ``[B, R]`` bool, False for rows whose keys were all masked.
    """

    attention: torch.Tensor
    valid_rows: torch.Tensor


def probe_attention_rows(
    q: torch.Tensor,
    k: torch.Tensor,
    query_rows: torch.Tensor | Sequence[int] | None,
    *,
    mask: torch.Tensor | None = None,
    scale: float | None = None,
    rows_already_selected: bool = False,
    compute_dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-key softmax probabilities for the selected rows: ``([B, H, R, Lk], valid_rows [B, R])``.

    ``query_rows`` is ``[R]`` (the same rows for every sample) or ``[B, R]`` (per-sample rows, e.g. when
    action tokens sit at different positions because prompts have different lengths). With
    ``rows_already_selected=True``, ``q`` already holds only those rows (``[B, H, R, d]``) and
    ``query_rows`` is only used to pick the mask rows (it may then be None when ``mask`` is None or has
    a single query row). A mask may be full-length (``[..., Lq, Lk]``, its rows are selected here) or
    hold just the selected rows (``[..., R, Lk]``, e.g. from :func:`causal_row_mask`). Computed in ``compute_dtype`` (float32 by default) for a stable softmax.
    """
    b, h, lq, d, hk, lk = _check_qk(q, k)
    device = q.device
    q_sel, keep, bias = _select_rows_and_mask(q, k, query_rows, mask, rows_already_selected)
    n_rows = q_sel.shape[2]
    scale = 1.0 / math.sqrt(d) if scale is None else float(scale)

    # Grouped-query attention without copying k: [B, Hk, G, R, d] x [B, Hk, Lk, d] -> [B, Hk, G, R, Lk].
    groups = h // hk
    qg = q_sel.to(compute_dtype).reshape(b, hk, groups, n_rows, d)
    scores = torch.einsum("bkgrd,bkld->bkgrl", qg, k.to(compute_dtype)) * scale
    scores = scores.reshape(b, h, n_rows, lk)

    if keep is not None:
        keep = torch.broadcast_to(keep, scores.shape)
        if bias is not None:
            scores = scores + torch.where(keep, torch.broadcast_to(bias, scores.shape).to(compute_dtype), 0.0)
        scores = scores.masked_fill(~keep, float("-inf"))
        row_ok = keep.any(dim=-1)  # [B, H, R]
        # A fully masked row would softmax to NaN; give it finite scores and zero it afterwards.
        scores = torch.where(row_ok.unsqueeze(-1), scores, torch.zeros((), dtype=compute_dtype, device=device))
        probs = torch.softmax(scores, dim=-1) * row_ok.unsqueeze(-1).to(compute_dtype)
        valid_rows = row_ok.all(dim=1)  # a row is valid when every head can attend somewhere
    else:
        probs = torch.softmax(scores, dim=-1)
        valid_rows = torch.ones(b, n_rows, dtype=torch.bool, device=device)
    return probs, valid_rows


def probe_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    query_rows: torch.Tensor | Sequence[int] | None,
    key_cols: torch.Tensor | Sequence[int],
    *,
    mask: torch.Tensor | None = None,
    scale: float | None = None,
    rows_already_selected: bool = False,
    compute_dtype: torch.dtype = torch.float32,
) -> ProbeResult:
    """a-bar of one layer: mean over heads and valid query rows of ``softmax(q k^T * scale + mask)`` on ``key_cols``.

    Returns a :class:`ProbeResult` whose ``attention`` is ``[B, len(key_cols)]`` (float32 by default, graph
    kept). ``key_cols`` are key positions in the order the TokenGrid lists image tokens
    (``TokenGrid.key_indices()``). See the module docstring for mask and GQA conventions.
    """
    cols = _key_columns(key_cols, k.shape[-2] if k.dim() == 4 else None, q.device)
    probs, valid_rows = probe_attention_rows(
        q, k, query_rows, mask=mask, scale=scale, rows_already_selected=rows_already_selected,
        compute_dtype=compute_dtype,
    )
    img = probs.index_select(-1, cols)  # [B, H, R, N]
    return ProbeResult(_mean_over_valid_rows(img, valid_rows), valid_rows)


def causal_row_mask(
    query_rows: torch.Tensor, key_len: int, key_padding: torch.Tensor | None = None
) -> torch.Tensor:
    """Boolean causal mask for selected rows: ``[B or 1, 1, R, Lk]``, True where row ``r`` may see key ``j``.

    ``key_padding`` is the usual ``[B, Lk]`` attention mask (1/True = real token); padded keys are masked.
    Used when a host model runs fused causal attention with no explicit mask (``is_causal=True``).
    """
    rows = query_rows if query_rows.dim() == 2 else query_rows.unsqueeze(0)
    keys = torch.arange(key_len, device=rows.device)
    allowed = keys.view(1, 1, -1) <= rows.unsqueeze(-1)  # [B|1, R, Lk]
    if key_padding is not None:
        allowed = allowed & key_padding.to(device=rows.device, dtype=torch.bool).unsqueeze(1)
    return allowed.unsqueeze(1)


def in_backward() -> bool:
    """True while autograd runs a backward pass (e.g. a gradient-checkpointing recompute).

    Probes called from forward hooks use it to record forward passes only: a checkpointed layer's
    recompute calls attention again, and recording it would count that layer twice.
    """
    current = getattr(torch._C, "_current_graph_task_id", None)
    return current is not None and current() != -1


def outside_checkpoint() -> "torch.autograd.graph.saved_tensors_hooks":
    """Run a probe inside a gradient-checkpointed layer without changing what the checkpoint saves.

    Non-reentrant checkpointing intercepts every tensor saved for backward in its region and demands that
    the recompute saves the same number again; probe hooks only run in the forward pass (they are removed
    before backward), so the probe's own saved tensors are kept as ordinary saved tensors instead
    (``rows x L`` per layer, the probe's normal cost).
    """
    return torch.autograd.graph.saved_tensors_hooks(lambda t: t, lambda t: t)


def check_capture_has_grad(attention: torch.Tensor, what: str) -> None:
    """Fail loudly where captured attention silently lost its graph although gradients are on.

    The usual cause is reentrant gradient checkpointing: it runs the layer's forward under ``no_grad`` and
    recomputes it in backward, after the capture hooks are gone, so the AFP loss would get no gradient.
    """
    if torch.is_grad_enabled() and not attention.requires_grad:
        raise RuntimeError(
            f"{what}: the captured attention has no gradient, so the AFP loss cannot train anything. "
            "If gradient checkpointing is on, use its non-reentrant form "
            "(gradient_checkpointing_kwargs={'use_reentrant': False}); otherwise check that the attention "
            "layers have trainable parameters."
        )


def _select_rows_and_mask(
    q: torch.Tensor, k: torch.Tensor, query_rows: torch.Tensor | Sequence[int] | None, mask: torch.Tensor | None,
    rows_already_selected: bool,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """``(q rows [B, H, R, d], keep [B|1, H|1, R, Lk] bool or None, bias like keep or None)``, as the probe selects them.

    The one place query rows and mask rows are checked and selected, for the eager and the SDPA probe alike.
    """
    b, h, lq, d, hk, lk = _check_qk(q, k)
    rows = None if query_rows is None else _as_index(query_rows, "query_rows", q.device)
    if rows is not None:
        if rows.dim() not in (1, 2) or (rows.dim() == 2 and rows.shape[0] != b):
            raise ValueError(f"query_rows must be [R] or [B={b}, R], got shape {tuple(rows.shape)}")
        if rows.numel() == 0:
            raise ValueError("query_rows is empty: select at least one query row")
    if rows_already_selected:
        q_sel, n_rows = q, lq
        if rows is not None and rows.shape[-1] != n_rows:
            raise ValueError(f"q holds {n_rows} selected rows but query_rows has {rows.shape[-1]}")
    else:
        if rows is None:
            raise ValueError("query_rows is required unless rows_already_selected=True")
        if int(rows.min()) < 0 or int(rows.max()) >= lq:
            raise IndexError(f"query_rows must lie in [0, {lq}), got values in [{int(rows.min())}, {int(rows.max())}]")
        q_sel, n_rows = _gather_rows(q, rows, dim=2), rows.shape[-1]
    keep, bias = _keep_and_bias(mask)
    if keep is None:
        return q_sel, None, None
    m_rows = keep.shape[-2] if keep.dim() >= 2 else 1
    if (rows_already_selected and m_rows in (1, n_rows)) or (m_rows == n_rows and m_rows != lq):
        sel, mask_lq = None, m_rows  # the mask already holds the selected rows (or one broadcast row)
    else:
        if rows is None:
            raise ValueError("the mask has full query length; pass query_rows to select its rows")
        sel, mask_lq = rows, (m_rows if rows_already_selected else lq)
    keep = _mask_rows(keep, sel, b, h, mask_lq, lk, n_rows)
    bias = None if bias is None else _mask_rows(bias, sel, b, h, mask_lq, lk, n_rows)
    return q_sel, keep, bias


def _key_columns(key_cols: torch.Tensor | Sequence[int], lk: int | None, device: torch.device) -> torch.Tensor:
    """``key_cols`` as a non-empty 1-D index tensor, inside ``[0, lk)`` where ``lk`` is known."""
    cols = _as_index(key_cols, "key_cols", device)
    if cols.dim() != 1 or cols.numel() == 0:
        raise ValueError(f"key_cols must be a non-empty 1-D list of key positions, got shape {tuple(cols.shape)}")
    if lk is not None and (int(cols.min()) < 0 or int(cols.max()) >= lk):
        raise IndexError(f"key_cols must lie in [0, {lk}), got values in [{int(cols.min())}, {int(cols.max())}]")
    return cols


def _mean_over_valid_rows(img: torch.Tensor, valid_rows: torch.Tensor) -> torch.Tensor:
    """``[B, H, R, N]`` image-key probabilities -> ``[B, N]``: mean over heads and valid rows (all-zero without any)."""
    h = img.shape[1]
    weight = valid_rows.to(img.dtype)  # [B, R]
    n_valid = weight.sum(dim=1).clamp(min=1.0)  # samples with no valid row end up all-zero
    return torch.einsum("bhrn,br->bn", img, weight) / (h * n_valid).unsqueeze(-1)


def _open_keyless_rows(keep: torch.Tensor | None, b: int, h: int, n_rows: int, lk: int, device: torch.device
                       ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor]:
    """``(keep, row_ok, valid_rows)``: a row with no allowed key has no distribution, so it may see every key
    (``keep`` widened; its output is zeroed through ``row_ok [B, H, R]``, no NaN) and is not a valid row
    (``valid_rows [B, R]``: allowed keys in every head). Without a mask every row is valid."""
    if keep is None:
        return None, None, torch.ones(b, n_rows, dtype=torch.bool, device=device)
    row_ok = torch.broadcast_to(keep, (b, h, n_rows, lk)).any(dim=-1)  # [B, H, R]
    return keep | ~row_ok[..., None], row_ok, row_ok.all(dim=1)


def sdpa_probe_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    query_rows: torch.Tensor | Sequence[int] | None,
    key_cols: torch.Tensor | Sequence[int],
    *,
    mask: torch.Tensor | None = None,
    scale: float | None = None,
    rows_already_selected: bool = False,
) -> ProbeResult:
    """:func:`probe_attention` through the fused ``scaled_dot_product_attention`` kernel (the values trick).

    With the selected query rows, the layer's keys and, as values, the identity over the image-key columns
    (in chunks exactly the head size wide, so kernels that need ``Ev == E`` accept them), SDPA returns exactly
    those rows' attention probabilities on the image keys, differentiable in ``q`` and ``k``, without a score
    matrix in memory. Whichever SDPA backend is enabled runs it (callers pin one with
    ``torch.nn.attention.sdpa_kernel``); on the CPU that is the flash kernel, which takes masks and GQA. CUDA's
    flash kernel takes no arbitrary mask, so masked hosts get the memory-efficient kernel there.
    The result equals :func:`probe_attention`'s to float rounding (the tests hold it to 1e-6 in float32).
    """
    import torch.nn.functional as F

    b, h, _, d, hk, lk = _check_qk(q, k)
    cols = _key_columns(key_cols, lk, q.device)
    q_sel, keep, bias = _select_rows_and_mask(q, k, query_rows, mask, rows_already_selected)
    n_rows = q_sel.shape[2]
    attn_mask = None
    keep, row_ok, valid_rows = _open_keyless_rows(keep, b, h, n_rows, lk, q.device)
    if keep is not None:
        if bias is None:
            # One additive mask for every chunk: a boolean one is converted (and saved) by the kernel per call.
            zero = torch.zeros((), dtype=q.dtype, device=q.device)
            attn_mask = torch.where(keep, zero, torch.full((), float("-inf"), dtype=q.dtype, device=q.device))
        else:
            attn_mask = torch.where(keep, torch.where(torch.isfinite(bias), bias, 0.0), float("-inf")).to(q.dtype)
    n = cols.numel()
    parts = []
    for start in range(0, n, d):
        chunk = cols[start:start + d]
        eye = torch.zeros(lk, d, dtype=q.dtype, device=q.device)
        eye[chunk, torch.arange(chunk.numel(), device=q.device)] = 1.0
        v = eye.expand(b, hk, lk, d)
        out = F.scaled_dot_product_attention(q_sel, k, v, attn_mask=attn_mask, scale=scale, enable_gqa=hk != h)
        parts.append(out[..., : chunk.numel()])
    img = torch.cat(parts, dim=-1).to(torch.float32)  # [B, H, R, N]
    if row_ok is not None:
        img = img * row_ok[..., None].to(img.dtype)
    return ProbeResult(_mean_over_valid_rows(img, valid_rows), valid_rows)


class _FlexLogSumExp(torch.autograd.Function):
    """``lse[b, h, r] = logsumexp_j(q_r . k_j * scale + mask_rj)`` from flex attention, with an exact backward.

    The forward asks flex attention for the log-sum-exp alone (``return_aux=AuxRequest(lse=True)``), so the
    forward saves only ``q`` rows, ``k`` and ``lse``. The backward is the softmax-weighted key mean,
    ``d lse_r / d q_r = scale * sum_j P_rj k_j`` and ``d lse_r / d k_j = scale * P_rj q_r`` with
    ``P = exp(s - lse)``, recomputed for the selected rows only (transient, never saved); written out because
    flex attention has no backward on the CPU. The mask gets no gradient (hosts' masks are constants).
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, k: torch.Tensor, keep: torch.Tensor | None,  # type: ignore[override]
                bias: torch.Tensor | None, scale: float) -> torch.Tensor:
        lse = _flex_lse(q.detach(), k.detach(), keep, bias, scale)
        ctx.scale = scale
        ctx.save_for_backward(q, k, lse, keep, bias)
        return lse

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        q_in, k_in, lse, keep, bias = ctx.saved_tensors
        q, k = q_in.to(torch.float32), k_in.to(torch.float32)
        b, h, r, d = q.shape
        hk = k.shape[1]
        g = h // hk
        qg = q.reshape(b, hk, g, r, d)
        s = torch.einsum("bkgrd,bkld->bkgrl", qg, k) * ctx.scale
        s = s.reshape(b, h, r, -1)
        if bias is not None:
            s = s + torch.broadcast_to(bias, s.shape).to(s.dtype)
        if keep is not None:
            s = s.masked_fill(~torch.broadcast_to(keep, s.shape), float("-inf"))
        w = torch.exp(s - lse.unsqueeze(-1)) * grad.to(torch.float32).unsqueeze(-1)  # [B, H, R, Lk]: g_r P_rj
        wg = w.reshape(b, hk, g, r, -1)
        dq = torch.einsum("bkgrl,bkld->bkgrd", wg, k).reshape(b, h, r, d) * ctx.scale
        dk = torch.einsum("bkgrl,bkgrd->bkld", wg, qg) * ctx.scale
        return dq.to(q_in.dtype), dk.to(k_in.dtype), None, None, None


_COMPILED_FLEX: dict[str, object] = {}


def _flex_lse(q: torch.Tensor, k: torch.Tensor, keep: torch.Tensor | None, bias: torch.Tensor | None,
              scale: float) -> torch.Tensor:
    """The log-sum-exp of the selected rows' scores through ``flex_attention`` (compiled on CUDA, eager elsewhere:
    torch 2.11's compiled CPU flex returns no log-sum-exp)."""
    from torch.nn.attention.flex_attention import AuxRequest, flex_attention

    b, h, r, d = q.shape
    lk = k.shape[2]
    score_mod = None
    if keep is not None or bias is not None:
        kf = None if keep is None else torch.broadcast_to(keep, (b, h, r, lk))
        bf = None if bias is None else torch.broadcast_to(bias, (b, h, r, lk)).to(q.dtype)

        def score_mod(score, bi, hi, qi, ki):  # noqa: ANN001, ANN202 - flex's score_mod signature
            if bf is not None:
                score = score + bf[bi, hi, qi, ki]
            if kf is not None:
                score = torch.where(kf[bi, hi, qi, ki], score, -float("inf"))
            return score

    fn = flex_attention
    if q.is_cuda:
        fn = _COMPILED_FLEX.setdefault("cuda", torch.compile(flex_attention))  # type: ignore[assignment]
    v = q.new_zeros(b, k.shape[1], lk, d)
    with torch.no_grad():
        _, aux = fn(q, k, v, score_mod=score_mod, scale=scale, enable_gqa=k.shape[1] != h,  # type: ignore[operator]
                    return_aux=AuxRequest(lse=True))
    return aux.lse.to(torch.float32)


def flex_probe_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    query_rows: torch.Tensor | Sequence[int] | None,
    key_cols: torch.Tensor | Sequence[int],
    *,
    mask: torch.Tensor | None = None,
    scale: float | None = None,
    rows_already_selected: bool = False,
) -> ProbeResult:
    """:func:`probe_attention` from flex attention's log-sum-exp: ``P[r, cols] = exp(q_r . k_cols * scale + mask - lse_r)``.

    For hosts whose layers run ``torch.nn.attention.flex_attention``: flex returns the selected rows'
    log-sum-exp over *all* keys (``return_aux=AuxRequest(lse=True)``), and only the image-key columns' scores
    are formed (``[B, H, R, N_img]``, no ``R x L`` tensor saved). Exact (the normaliser is the full-key
    softmax's), differentiable in ``q`` and ``k`` through :class:`_FlexLogSumExp`'s written-out backward.
    Needs torch >= 2.9 (``AuxRequest``); on the CPU flex attention runs eagerly (its compiled CPU form returns
    no log-sum-exp), on CUDA compiled.
    """
    b, h, _, d, hk, lk = _check_qk(q, k)
    cols = _key_columns(key_cols, lk, q.device)
    q_sel, keep, bias = _select_rows_and_mask(q, k, query_rows, mask, rows_already_selected)
    n_rows = q_sel.shape[2]
    scale = 1.0 / math.sqrt(d) if scale is None else float(scale)
    bias_f = None
    if keep is not None and bias is not None:  # the additive part on allowed keys only (masked ones go through keep)
        bias_f = torch.where(keep, bias, 0.0).to(torch.float32)
    keep, row_ok, valid_rows = _open_keyless_rows(keep, b, h, n_rows, lk, q.device)  # finite lse there, zeroed below
    lse = _FlexLogSumExp.apply(q_sel, k, keep, bias_f, scale)  # [B, H, R] float32
    groups = h // hk
    k_img = k.index_select(2, cols).to(torch.float32)  # [B, Hk, N, d]
    qg = q_sel.to(torch.float32).reshape(b, hk, groups, n_rows, d)
    s = (torch.einsum("bkgrd,bknd->bkgrn", qg, k_img) * scale).reshape(b, h, n_rows, -1)
    if keep is not None:
        keep_img = torch.broadcast_to(keep, (b, h, n_rows, lk)).index_select(-1, cols)
        if bias_f is not None:
            s = s + torch.broadcast_to(bias_f, (b, h, n_rows, lk)).index_select(-1, cols)
        s = s.masked_fill(~keep_img, float("-inf"))
    img = torch.exp(s - lse.unsqueeze(-1))  # [B, H, R, N]
    if row_ok is not None:
        img = img * row_ok[..., None].to(img.dtype)
    return ProbeResult(_mean_over_valid_rows(img, valid_rows), valid_rows)
