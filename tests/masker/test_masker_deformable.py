"""The grid_sample deformable attention against a dense tent-kernel reference, values and gradients."""

from __future__ import annotations

import torch

from afp.masker.deformable import MultiScaleDeformableAttention, deformable_sample, deformable_sample_dense


def _case(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shapes = [(5, 7), (3, 4), (2, 2)]
    b, q, m, dh, p = 2, 6, 2, 3, 3
    s = sum(h * w for h, w in shapes)
    value = torch.randn(b, s, m, dh, generator=g, dtype=torch.float64)
    # Locations spread beyond [0, 1] so zero padding at the borders is exercised too.
    loc = torch.rand(b, q, m, len(shapes), p, 2, generator=g, dtype=torch.float64) * 1.3 - 0.15
    w = torch.rand(b, q, m, len(shapes) * p, generator=g, dtype=torch.float64).softmax(-1).view(b, q, m, len(shapes), p)
    return value, shapes, loc, w


def test_matches_dense_reference():
    value, shapes, loc, w = _case()
    fast = deformable_sample(value, shapes, loc, w)
    dense = deformable_sample_dense(value, shapes, loc, w)
    assert fast.shape == (2, 6, 6)
    torch.testing.assert_close(fast, dense, rtol=1e-10, atol=1e-10)


def test_gradients_match_dense_reference():
    value, shapes, loc, w = _case(1)
    grads = []
    for fn in (deformable_sample, deformable_sample_dense):
        v, l_, ww = (t.clone().requires_grad_(True) for t in (value, loc, w))
        out = fn(v, shapes, l_, ww)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        grads.append((v.grad, l_.grad, ww.grad))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8)


def test_sampling_at_pixel_centre_reads_that_pixel():
    shapes = [(4, 5)]
    value = torch.arange(20, dtype=torch.float64).view(1, 20, 1, 1)
    i, j = 2, 3
    loc = torch.tensor([(j + 0.5) / 5, (i + 0.5) / 4], dtype=torch.float64).view(1, 1, 1, 1, 1, 2)
    out = deformable_sample(value, shapes, loc, torch.ones(1, 1, 1, 1, 1, dtype=torch.float64))
    assert out.item() == i * 5 + j


def test_module_trains_on_cpu():
    torch.manual_seed(0)
    attn = MultiScaleDeformableAttention(d_model=16, n_levels=2, n_heads=4, n_points=2)
    shapes = [(6, 6), (3, 3)]
    value = torch.randn(2, 45, 16, requires_grad=True)
    query = torch.randn(2, 5, 16, requires_grad=True)
    ref = torch.rand(2, 5, 2, 2)
    out = attn(query, ref, value, shapes)
    assert out.shape == (2, 5, 16)
    out.square().mean().backward()
    for name, p in attn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert value.grad.abs().sum() > 0
    # At init, offsets and weights ignore the query (zero weight matrices, as in Deformable DETR);
    # once they are non-zero, the query steers the sampling and receives gradient.
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_(0, 0.1)
        attn.attention_weights.weight.normal_(0, 0.1)
    query.grad = None
    attn(query, ref, value, shapes).square().mean().backward()
    assert query.grad.abs().sum() > 0
