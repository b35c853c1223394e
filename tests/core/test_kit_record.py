"""The kit's AttentionRecord and the fused (SDPA values-trick) probe against plain eager attention.

The SDPA tests pin the CPU flash kernel with ``sdpa_kernel([FLASH_ATTENTION])``: a silent fallback to the
math kernel would raise there, so the fused path is what is measured.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from afp.kit import AttentionRecord, TokenGrid, ViewGrid, probe_attention, sdpa_probe_attention

FLASH = [SDPBackend.FLASH_ATTENTION]


def eager_abar(q, k, rows, cols, mask=None, scale=None):
    """Independent float64 a-bar: full softmax over all keys (GQA by repeat_interleave), rows, image columns."""
    q64, k64 = q.double(), k.double().repeat_interleave(q.shape[1] // k.shape[1], dim=1)
    s = q64 @ k64.transpose(-1, -2) * (scale or 1 / math.sqrt(q.shape[-1]))
    if mask is not None:
        s = s.masked_fill(~mask, -math.inf) if mask.dtype == torch.bool else s + mask.double()
    p = torch.softmax(s, -1)[:, :, rows][..., cols]
    return p.mean(dim=(1, 2))


def qk(b=2, h=4, hk=2, lq=12, lk=30, d=8, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, lq, d, generator=g, dtype=dtype).requires_grad_()
    k = torch.randn(b, hk, lk, d, generator=g, dtype=dtype).requires_grad_()
    return q, k


ROWS, COLS = [3, 7, 11], list(range(2, 21))  # 19 image columns: three head-size chunks, the last one partial


@pytest.mark.parametrize("masked", [None, "bool", "float"])
@pytest.mark.parametrize("hk", [4, 2, 1])
def test_sdpa_probe_equals_eager_values_and_gradients(masked, hk):
    q, k = qk(hk=hk)
    mask = None
    if masked:
        keep = torch.rand(2, 1, 12, 30, generator=torch.Generator().manual_seed(1)) > 0.3
        keep[..., 2] = True
        mask = keep if masked == "bool" else torch.where(keep, 0.25, torch.finfo(torch.float32).min)
    ref = eager_abar(q, k, ROWS, COLS, mask)
    with sdpa_kernel(FLASH):
        fused = sdpa_probe_attention(q, k, ROWS, COLS, mask=mask).attention
    probe = probe_attention(q, k, ROWS, COLS, mask=mask).attention
    assert (fused.double() - ref).abs().max() < 1e-6
    assert (fused - probe).abs().max() < 1e-6
    w = torch.randn(fused.shape, generator=torch.Generator().manual_seed(2))
    gq_f, gk_f = torch.autograd.grad((fused * w).sum(), (q, k))
    gq_p, gk_p = torch.autograd.grad((probe * w).sum(), (q, k))
    assert (gq_f - gq_p).abs().max() < 1e-6 and (gk_f - gk_p).abs().max() < 1e-6


def test_sdpa_probe_fully_masked_rows_and_per_sample_rows_give_no_nan():
    q, k = qk()
    keep = torch.ones(2, 1, 12, 30, dtype=torch.bool)
    keep[0, :, 7] = False  # sample 0: row 7 sees nothing
    rows = torch.tensor([[3, 7], [5, 9]])
    with sdpa_kernel(FLASH):
        res = sdpa_probe_attention(q, k, rows, COLS, mask=keep)
    ref = probe_attention(q, k, rows, COLS, mask=keep)
    assert torch.isfinite(res.attention).all() and torch.equal(res.valid_rows, ref.valid_rows)
    assert (res.attention - ref.attention).abs().max() < 1e-6
    g = torch.autograd.grad(res.attention.sum(), q)[0]
    assert torch.isfinite(g).all()


def test_sdpa_probe_bf16_within_stated_tolerance():
    """bf16 inputs: within 2e-2 of the float64 reference (bf16 carries 8 mantissa bits)."""
    q, k = qk(dtype=torch.bfloat16)
    with sdpa_kernel(FLASH):
        fused = sdpa_probe_attention(q, k, ROWS, COLS).attention
    assert (fused.double() - eager_abar(q, k, ROWS, COLS)).abs().max() < 2e-2


def test_sdpa_probe_under_torch_compile():
    q, k = qk()
    fn = torch.compile(lambda q, k: sdpa_probe_attention(q, k, ROWS, COLS).attention, backend="eager")
    out = fn(q, k)
    assert (out.double() - eager_abar(q, k, ROWS, COLS)).abs().max() < 1e-6
    assert out.requires_grad


def _grid() -> TokenGrid:
    return TokenGrid((ViewGrid("a", 2, 3, 3), ViewGrid("b", 14, 2, 3, row_stride=4)))


@pytest.mark.parametrize("kernel", ["probe", "sdpa"])
def test_record_add_qk_reference_equals_fast_path(kernel):
    grid = _grid()
    q, k = qk()
    rec = AttentionRecord(grid, reference=True)
    with sdpa_kernel(FLASH):
        rec.add_qk(q, k, ROWS, 0, kernel=kernel)
        rec.add_qk(q * 0.5, k, ROWS, 1, kernel=kernel)
    assert rec.layer_attention.shape == (2, 2, grid.n_tokens) and rec.layer_ids == [0, 1]
    assert (rec.attention.double() - rec.reference_attention()).abs().max() < 1e-6
    cols = grid.key_indices().tolist()
    ref0 = eager_abar(q, k, ROWS, cols)
    assert (rec.layers[0].double() - ref0).abs().max() < 1e-6


def test_record_add_probs_reference_uses_key_indices():
    grid = _grid()
    probs = torch.softmax(torch.randn(2, 4, 6, 30), -1)
    rec = AttentionRecord(grid, reference=True)
    rec.add_probs(probs, slice(2, 5), 0)
    rec.add_probs(probs, [0, 5], 1)
    expect = torch.stack([probs[:, :, 2:5][..., grid.key_indices()].mean((1, 2)),
                          probs[:, :, [0, 5]][..., grid.key_indices()].mean((1, 2))]).mean(0)
    assert (rec.attention - expect).abs().max() < 1e-6
    assert (rec.reference_attention() - expect.double()).abs().max() < 1e-6


def test_record_refuses_wrong_grid_and_empty_results():
    rec = AttentionRecord(_grid())
    with pytest.raises(RuntimeError, match="no attention was recorded"):
        rec.attention
    with pytest.raises(RuntimeError, match="TokenGrid needs at least"):
        rec.add_probs(torch.softmax(torch.randn(1, 2, 3, 10), -1), slice(None), 0)
    with pytest.raises(RuntimeError, match="reference=True"):
        rec.reference_attention()
