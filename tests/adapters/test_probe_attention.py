"""The attention probe equals the rows of a full eager softmax, with the same gradients."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from afp.kit import AttentionRecord, TokenGrid, ViewGrid
from afp.kit.probe import causal_row_mask, probe_attention, probe_attention_rows


def eager_probs(q, k, mask=None):
    """The reference: full [B, H, L, L] eager attention probabilities (GQA by repeat_interleave)."""
    h, hk = q.shape[1], k.shape[1]
    k = k.repeat_interleave(h // hk, dim=1)
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else scores + mask
    return torch.softmax(scores, dim=-1)


def eager_abar(q, k, rows, cols, mask=None):
    p = eager_probs(q, k, mask)
    if rows.dim() == 1:
        sel = p[:, :, rows]
    else:
        sel = torch.stack([p[b][:, rows[b]] for b in range(p.shape[0])])
    return sel[..., cols].mean(dim=(1, 2))


def _qk(b=2, h=4, hk=4, lq=23, lk=23, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, lq, d, generator=g, dtype=torch.float64).requires_grad_(True)
    k = torch.randn(b, hk, lk, d, generator=g, dtype=torch.float64).requires_grad_(True)
    return q, k


def _compare(q, k, rows, cols, mask=None):
    ref = eager_abar(q, k, rows, cols, mask)
    got = probe_attention(q, k, rows, cols, mask=mask, compute_dtype=torch.float64).attention
    diff = (ref - got).abs().max().item()
    assert diff < 1e-5, diff
    w = torch.randn_like(ref)
    g_ref = torch.autograd.grad((ref * w).sum(), (q, k))
    g_got = torch.autograd.grad((got * w).sum(), (q, k))
    for a, b in zip(g_ref, g_got):
        assert (a - b).abs().max().item() < 1e-5
        assert b.abs().sum() > 0  # the gradient really flows into q and k
    return diff


def test_rows_equal_eager_softmax_no_mask():
    q, k = _qk()
    _compare(q, k, torch.tensor([3, 7, 22]), torch.arange(1, 17))


def test_float32_matches_float32_eager_within_1e5():
    q, k = _qk()
    q32, k32 = q.detach().float().requires_grad_(), k.detach().float().requires_grad_()
    rows, cols = torch.tensor([20, 21, 22]), torch.arange(2, 18)
    ref = eager_abar(q32, k32, rows, cols)
    got = probe_attention(q32, k32, rows, cols).attention
    assert (ref - got).abs().max().item() < 1e-5
    (gq_ref,) = torch.autograd.grad(ref.square().sum(), q32)
    (gq_got,) = torch.autograd.grad(got.square().sum(), q32)
    assert (gq_ref - gq_got).abs().max().item() < 1e-5


def test_gqa_matches_repeat_kv():
    q, k = _qk(h=8, hk=2)
    _compare(q, k, torch.tensor([0, 5, 9]), torch.tensor([1, 2, 3, 10, 11]))


def test_boolean_causal_and_padding_mask():
    q, k = _qk(lq=12, lk=12)
    pad = torch.ones(2, 12, dtype=torch.bool)
    pad[1, 9:] = False  # sample 1 is right-padded
    rows = torch.tensor([[6, 7, 8], [4, 5, 8]])  # per-sample rows
    mask = causal_row_mask(torch.arange(12).expand(2, 12), 12, pad)  # [B, 1, L, L]
    _compare(q, k, rows, torch.arange(1, 6), mask=mask)


def test_additive_hf_style_mask_with_finfo_min():
    q, k = _qk(lq=10, lk=10)
    allowed = torch.tril(torch.ones(10, 10, dtype=torch.bool))
    add = torch.zeros(10, 10, dtype=torch.float64).masked_fill(~allowed, torch.finfo(torch.float64).min)
    add = add + 0.3 * torch.randn(10, 10, dtype=torch.float64) * allowed  # a real additive bias too
    _compare(q, k, torch.tensor([4, 9]), torch.arange(0, 5), mask=add[None, None])


def test_rows_already_selected_with_full_mask():
    q, k = _qk(lq=10, lk=10)
    rows = torch.tensor([4, 8])
    mask = torch.tril(torch.ones(10, 10, dtype=torch.bool))[None, None]
    ref = probe_attention(q, k, rows, [0, 1, 2], mask=mask, compute_dtype=torch.float64).attention
    got = probe_attention(q[:, :, rows], k, rows, [0, 1, 2], mask=mask, rows_already_selected=True,
                          compute_dtype=torch.float64).attention
    assert torch.allclose(ref, got)


def test_fully_masked_rows_are_left_out_and_give_no_nan():
    q, k = _qk(lq=6, lk=6)
    mask = torch.ones(2, 1, 6, 6, dtype=torch.bool)
    mask[0, :, 2] = False  # sample 0: row 2 sees nothing
    mask[1, :, 2:4] = False  # sample 1: both selected rows see nothing
    rows = torch.tensor([2, 3])
    res = probe_attention(q, k, rows, torch.arange(6), mask=mask, compute_dtype=torch.float64)
    assert res.valid_rows.tolist() == [[False, True], [False, False]]
    # sample 0 is row 3 alone (not averaged with a zero row); sample 1 is all zero
    ref0 = eager_probs(q, k)[0, :, 3].mean(0)
    assert torch.allclose(res.attention[0], ref0)
    assert torch.all(res.attention[1] == 0)
    gq, gk = torch.autograd.grad(res.attention.sum(), (q, k))
    assert torch.isfinite(gq).all() and torch.isfinite(gk).all()


def test_bad_inputs_name_what_was_expected():
    q, k = _qk()
    with pytest.raises(ValueError, match="multiple of key heads"):
        probe_attention(q, k[:, :3], [1], [1])
    with pytest.raises(IndexError, match="query_rows"):
        probe_attention(q, k, [99], [1])
    with pytest.raises(IndexError, match="key_cols"):
        probe_attention(q, k, [1], [99])
    with pytest.raises(ValueError, match="does not broadcast"):
        probe_attention(q, k, [1], [1], mask=torch.ones(3, 1, 23, 23, dtype=torch.bool))
    with pytest.raises(TypeError, match="bool"):
        probe_attention(q, k, [1], [1], mask=torch.ones(23, 23, dtype=torch.long))


def _grid(n: int) -> TokenGrid:
    return TokenGrid((ViewGrid("cam", 0, 1, n),))


def test_record_stack_and_mean():
    rec = AttentionRecord(_grid(3))
    rec.add(torch.ones(2, 3))
    rec.add(3 * torch.ones(2, 3))
    assert rec.layer_attention.shape == (2, 2, 3)
    assert torch.all(rec.attention == 2)
    with pytest.raises(RuntimeError, match="no attention was recorded"):
        AttentionRecord(_grid(3)).attention


def test_record_ignores_checkpoint_recompute():
    """A checkpointed layer runs its forward again during backward: only the forward call is recorded."""
    from torch.utils.checkpoint import checkpoint

    rec = AttentionRecord(_grid(2))
    lin = torch.nn.Linear(4, 4)

    def layer(x):
        q = lin(x).view(1, 1, 5, 4)
        rec.add(probe_attention(q, q, [4], [0, 1]).attention)
        return q.sum()

    x = torch.randn(5, 4, requires_grad=True)
    out = checkpoint(layer, x, use_reentrant=False)
    out.backward()
    assert len(rec) == 1


@settings(max_examples=40, deadline=None)
@given(
    b=st.integers(1, 3),
    hk=st.integers(1, 3),
    groups=st.integers(1, 3),
    length=st.integers(2, 12),
    n_rows=st.integers(1, 4),
    density=st.floats(0.0, 1.0),
    additive=st.booleans(),
    seed=st.integers(0, 10_000),
)
def test_property_no_nan_and_rows_sum_to_at_most_one(b, hk, groups, length, n_rows, density, additive, seed):
    g = torch.Generator().manual_seed(seed)
    h = hk * groups
    q = (10 * torch.randn(b, h, length, 8, generator=g)).requires_grad_(True)
    k = (10 * torch.randn(b, hk, length, 8, generator=g)).requires_grad_(True)
    allowed = torch.rand(b, 1, length, length, generator=g) < density  # may mask whole rows
    mask = allowed if not additive else torch.zeros(allowed.shape).masked_fill(~allowed, float("-inf"))
    rows = torch.randint(0, length, (n_rows,), generator=g)
    res = probe_attention(q, k, rows, torch.arange(length), mask=mask)
    assert torch.isfinite(res.attention).all()
    sums = res.attention.sum(-1)
    assert torch.all(sums <= 1 + 1e-5)
    # valid samples sum to one over all keys; samples without a valid row are exactly zero
    has_valid = res.valid_rows.any(-1)
    assert torch.allclose(sums[has_valid], torch.ones_like(sums[has_valid]), atol=1e-5)
    assert torch.all(res.attention[~has_valid] == 0)
    gq, gk = torch.autograd.grad(res.attention.square().sum(), (q, k), allow_unused=False)
    assert torch.isfinite(gq).all() and torch.isfinite(gk).all()
    probs, _ = probe_attention_rows(q, k, rows, mask=mask)
    assert probs.shape == (b, h, n_rows, length)


def test_mask_holding_only_the_selected_rows():
    q, k = _qk(lq=12, lk=12)
    rows = torch.tensor([[6, 7, 8], [4, 5, 8]])
    pad = torch.ones(2, 12, dtype=torch.bool)
    pad[0, 10:] = False
    full = causal_row_mask(torch.arange(12).expand(2, 12), 12, pad)
    ref = probe_attention(q, k, rows, torch.arange(1, 6), mask=full, compute_dtype=torch.float64).attention
    got = probe_attention(q, k, rows, torch.arange(1, 6), mask=causal_row_mask(rows, 12, pad),
                          compute_dtype=torch.float64).attention
    assert torch.allclose(ref, got)


def test_probe_inside_a_checkpoint_that_recomputes_without_it():
    """Capture hooks exist only during the forward pass; outside_checkpoint keeps the checkpoint's
    saved-tensor count equal between the forward and its hook-free recompute."""
    from torch.utils.checkpoint import checkpoint

    from afp.kit.probe import check_capture_has_grad, outside_checkpoint

    lin = torch.nn.Linear(4, 4)
    rec = AttentionRecord(_grid(2))
    state = {"hooked": True}

    def layer(x):
        q = lin(x).view(1, 1, 5, 4)
        if state["hooked"]:
            with outside_checkpoint():
                rec.add(probe_attention(q, q, [4], [0, 1]).attention)
        return q.sum()

    x = torch.randn(5, 4, requires_grad=True)
    out = checkpoint(layer, x, use_reentrant=False)
    state["hooked"] = False  # the capture context has exited before backward
    (out + rec.attention.sum()).backward()
    assert lin.weight.grad is not None and len(rec) == 1
    with pytest.raises(RuntimeError, match="use_reentrant"):
        check_capture_has_grad(torch.ones(2, 3), "test")  # grad mode on, but no graph
    with torch.no_grad():
        check_capture_has_grad(torch.ones(2, 3), "test")  # evaluation: fine
