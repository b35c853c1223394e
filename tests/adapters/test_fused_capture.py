"""Attention rows read through fused kernels equal the eager probabilities; the hosts' SDPA swaps equal their eager
attention; capture runs under ``torch.compile``.

Every SDPA call here runs under ``torch.nn.attention.sdpa_kernel([backend])`` with one backend only, so a silent
fallback to another kernel raises instead of passing. On this CPU the SDPA backends are MATH and FLASH_ATTENTION
(the CPU flash kernel); both take boolean and additive masks and grouped-query attention in torch 2.11, so both
are tested (EFFICIENT_ATTENTION and cuDNN are CUDA-only; CUDA's flash kernel takes no arbitrary mask, which is
why masked hosts get the memory-efficient kernel there, see docs/kit.md). Flex attention runs eagerly on the CPU
(its compiled CPU form has no backward and no log-sum-exp in torch 2.11); the flex route's backward is afp's own.

Tolerances: float32 results within 1e-6 of the float64 eager probabilities (values and gradients); the hosts'
SDPA functions against their float32 eager functions within 1e-6 (values) and 1e-6 of the largest gradient entry
(both sides round in float32); bfloat16
inputs within 2e-2 (bf16 keeps 8 mantissa bits: probabilities of order 0.05 carry about 2e-4 absolute error per
entry, the a-bar mean stays far inside 2e-2).
"""

from __future__ import annotations

import math
import time
import warnings

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from afp.kit import AttentionRecord, TokenGrid, ViewGrid, causal_row_mask
from afp.kit.probe import flex_probe_attention, sdpa_probe_attention

BACKENDS = [SDPBackend.FLASH_ATTENTION, SDPBackend.MATH]
ROWS, COLS = [5, 9, 13], list(range(1, 20))  # 19 image keys: two head-size chunks of 16, the last one partial


def eager(q, k, rows, cols, mask=None):
    """float64 eager attention: full ``[B, H, L, L]`` softmax over all keys, then rows (``[R]`` or ``[B, R]``), columns."""
    q64, k64 = q.double(), k.double().repeat_interleave(q.shape[1] // k.shape[1], dim=1)
    s = q64 @ k64.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if mask is not None:
        s = s.masked_fill(~mask, -math.inf) if mask.dtype == torch.bool else s + mask.double()
    p = torch.softmax(s, -1)
    rows = torch.as_tensor(rows)
    if rows.dim() == 1:
        sel = p[:, :, rows]
    else:
        sel = torch.stack([p[b][:, rows[b]] for b in range(p.shape[0])])
    return sel[..., cols].mean(dim=(1, 2))


def make_qk(h=4, hk=4, length=24, d=16, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(2, h, length, d, generator=g).to(dtype).requires_grad_()
    k = torch.randn(2, hk, length, d, generator=g).to(dtype).requires_grad_()
    return q, k


def padded_causal(length=24):
    """Causal mask with right padding: sample 1's last 3 keys are padding (``[B, 1, L, L]`` bool)."""
    pad = torch.ones(2, length, dtype=torch.bool)
    pad[1, length - 3:] = False
    return causal_row_mask(torch.arange(length).expand(2, length), length, pad)


def masks(kind: str, length=24):
    if kind == "none":
        return None
    keep = padded_causal(length)
    if kind == "bool":
        return keep
    bias = 0.2 * torch.randn(2, 1, length, length, generator=torch.Generator().manual_seed(4))
    return torch.where(keep, bias, torch.finfo(torch.float32).min)  # HF-style additive mask with a real bias


def check_equal(got, ref, q, k, tol=1e-6):
    assert (got.double() - ref).abs().max() < tol
    w = torch.randn(ref.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    g_got = torch.autograd.grad((got.double() * w).sum(), (q, k))
    g_ref = torch.autograd.grad((ref * w).sum(), (q, k))
    for a, b in zip(g_got, g_ref):
        assert torch.isfinite(a).all() and float(b.abs().sum()) > 0
        assert (a.double() - b).abs().max() < tol


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.name)
@pytest.mark.parametrize("kind", ["none", "bool", "additive"])
@pytest.mark.parametrize("hk", [4, 2, 1], ids=lambda n: f"hk{n}")
def test_sdpa_rows_equal_eager_probabilities(backend, kind, hk):
    q, k = make_qk(hk=hk)
    mask = masks(kind)
    rows = torch.tensor([[5, 9, 15], [4, 9, 12]])  # per-sample rows; sample 1's row 12 sees padded keys masked
    with sdpa_kernel([backend]):
        got = sdpa_probe_attention(q, k, rows, COLS, mask=mask).attention
    check_equal(got, eager(q, k, rows, COLS, mask), q, k)


@pytest.mark.parametrize("kind", ["none", "bool", "additive"])
@pytest.mark.parametrize("hk", [4, 1], ids=lambda n: f"hk{n}")
def test_flex_rows_equal_eager_probabilities(kind, hk):
    q, k = make_qk(hk=hk)
    mask = masks(kind)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "flex_attention called without torch.compile": eager on the CPU, by design
        got = flex_probe_attention(q, k, ROWS, COLS, mask=mask).attention
    check_equal(got, eager(q, k, ROWS, COLS, mask), q, k)


def test_flex_and_sdpa_fully_masked_rows_are_left_out_without_nan():
    q, k = make_qk()
    keep = padded_causal().clone()
    keep[0, :, 9] = False  # sample 0: selected row 9 sees nothing
    with sdpa_kernel([SDPBackend.FLASH_ATTENTION]):
        fused = sdpa_probe_attention(q, k, ROWS, COLS, mask=keep)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        flex = flex_probe_attention(q, k, ROWS, COLS, mask=keep)
    expect = eager(q, k, [5, 13], COLS, keep)[0]  # sample 0 is rows 5 and 13 alone
    for res in (fused, flex):
        assert res.valid_rows.tolist() == [[True, False, True], [True, True, True]]
        assert (res.attention[0].double() - expect).abs().max() < 1e-6
        assert all(torch.isfinite(g).all() for g in torch.autograd.grad(res.attention.sum(), (q, k)))


@pytest.mark.parametrize("route", ["sdpa", "flex"])
def test_bf16_within_stated_tolerance(route):
    q, k = make_qk(hk=2, dtype=torch.bfloat16)
    mask = masks("bool")
    with sdpa_kernel([SDPBackend.FLASH_ATTENTION]), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fn = sdpa_probe_attention if route == "sdpa" else flex_probe_attention
        got = fn(q, k, ROWS, COLS, mask=mask).attention
    assert (got.double() - eager(q, k, ROWS, COLS, mask)).abs().max() < 2e-2
    assert got.requires_grad


def test_record_add_qk_flex_equals_reference():
    grid = TokenGrid((ViewGrid("cam", 1, 3, 4),))
    q, k = make_qk(hk=2)
    rec = AttentionRecord(grid, reference=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec.add_qk(q, k, ROWS, 0, mask=masks("bool"), kernel="flex")
    assert (rec.attention.double() - rec.reference_attention()).abs().max() < 1e-6
    with pytest.raises(ValueError, match="kernel must be one of"):
        rec.add_qk(q, k, ROWS, 1, kernel="eager")


# -- the hosts' SDPA swaps equal their eager attention ---------------------------------------------------------

def _host_inputs(h=4, hk=2, length=12, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(2, length, n, d, generator=g).requires_grad_() for n in (h, hk, hk))
    keep = padded_causal(length)[:, 0].clone()  # [B, L, L]
    keep[1, -1] = False  # a query row with no allowed key (a padded token): eager gives it uniform attention
    return q, k, v, keep


def _output_weights(shape, keep):
    """Random output gradients, zero on query rows with no allowed key.

    Such rows (padded tokens) get the same values from SDPA and eager (uniform over all keys), but eager's
    ``torch.where`` passes them no gradient into q and k while SDPA's additive mask does; no loss reads them
    (they are padding, and no valid token attends to a padded key), so training is unchanged. The test
    holds the values on those rows too.
    """
    w = torch.randn(shape, generator=torch.Generator().manual_seed(1))
    row_ok = keep.any(-1)  # [B, L]
    return w * row_ok.view(row_ok.shape[0], row_ok.shape[1], *([1] * (len(shape) - 2))).to(w.dtype)


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.name)
def test_smolvla_sdpa_attention_equals_its_eager_attention(backend):
    from lerobot.policies.smolvla.smolvlm_with_expert import SmolVLMWithExpertModel

    from afp_adapters.smolvla.capture import sdpa_attention

    q, k, v, keep = _host_inputs()

    class Heads:  # the two attributes eager_attention_forward reads from the model
        num_attention_heads, num_key_value_heads = 4, 2

    ref = SmolVLMWithExpertModel.eager_attention_forward(Heads(), keep, 2, 16, q, k, v)
    with sdpa_kernel([backend]):
        got = sdpa_attention(keep, 2, 16, q, k, v)
    assert (got - ref).abs().max() < 1e-6
    w = _output_weights(ref.shape, keep)
    for a, b in zip(torch.autograd.grad((got * w).sum(), (q, k, v)), torch.autograd.grad((ref * w).sum(), (q, k, v))):
        assert (a - b).abs().max() <= 1e-6 * b.abs().max() and float(b.abs().sum()) > 0  # float32 vs float32


@pytest.mark.parametrize("backend", BACKENDS, ids=lambda b: b.name)
def test_pi05_gemma_sdpa_attention_equals_gemma_eager(backend):
    from transformers.models.gemma import modeling_gemma

    from afp_adapters.pi05.capture import _DISPATCH, gemma_sdpa_attention

    eager_fn = modeling_gemma.eager_attention_forward
    eager_fn = getattr(eager_fn, _DISPATCH, eager_fn)  # the original under afp's dispatcher, if installed
    q, k, v, keep = (t.transpose(1, 2) if t.dim() == 4 else t for t in _host_inputs())
    q, k, v = (t.detach().requires_grad_() for t in (q, k, v))
    mask = torch.where(keep[:, None], 0.0, -2.3819763e38)  # pi0.5's additive mask value

    class Module(torch.nn.Module):
        num_key_value_groups = 2

    m = Module().train()
    ref, _ = eager_fn(m, q, k, v, mask, 0.25)
    with sdpa_kernel([backend]):
        got, weights = gemma_sdpa_attention(m, q, k, v, mask, 0.25)
    assert weights is None and (got - ref).abs().max() < 1e-6
    w = _output_weights(ref.shape, keep)  # out is [B, L, H, d]
    for a, b in zip(torch.autograd.grad((got * w).sum(), (q, k, v)), torch.autograd.grad((ref * w).sum(), (q, k, v))):
        assert (a - b).abs().max() <= 1e-6 * b.abs().max() and float(b.abs().sum()) > 0  # float32 vs float32


# -- torch.compile ----------------------------------------------------------------------------------------------

class TinyLayer(torch.nn.Module):
    """One attention layer on SDPA, with its a-bar read through the values trick in the same forward."""

    def __init__(self, width=32, heads=2):
        super().__init__()
        self.heads = heads
        self.qkv = torch.nn.Linear(width, 3 * width)

    def forward(self, x: torch.Tensor, rec: AttentionRecord, mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        rec.add_qk(q, k, ROWS, 0, mask=mask, kernel="sdpa")
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask).sum()


def test_capture_under_torch_compile():
    """The layer under ``torch.compile`` (dynamo + AOT autograd, ``backend="aot_eager"``): same a-bar, same
    gradients, the record written from inside the compiled forward. Inductor's code generation took 119 s for
    this layer on the shared 2-core CPU, so the inductor run (LeRobot's ``compile_model``) is
    ``scripts/check_compile_capture.py``."""
    torch.manual_seed(0)
    layer, x, mask = TinyLayer(), torch.randn(2, 24, 32), padded_causal()
    rec_eager, rec_comp = AttentionRecord(TokenGrid((ViewGrid("cam", 1, 3, 4),))), None
    out = layer(x, rec_eager, mask)
    compiled = torch.compile(layer, backend="aot_eager")
    t0 = time.perf_counter()
    rec_comp = AttentionRecord(rec_eager.grid)
    out_c = compiled(x, rec_comp, mask)
    print(f"torch.compile of the tiny layer: {time.perf_counter() - t0:.1f} s")
    assert len(rec_comp) == 1 and rec_comp.attention.requires_grad
    assert (rec_comp.attention - rec_eager.attention).abs().max() < 1e-6
    assert (out_c - out).abs() < 1e-4
    g = torch.autograd.grad((out + rec_eager.attention.square().sum()), layer.qkv.weight)[0]
    g_c = torch.autograd.grad((out_c + rec_comp.attention.square().sum()), layer.qkv.weight)[0]
    assert (g - g_c).abs().max() < 1e-5


def test_unknown_host_attention_option_is_a_user_error():
    from afp.errors import UserError
    from afp_adapters.pi05.adapter import PI05Adapter
    from afp_adapters.smolvla.adapter import SmolVLAAdapter

    for cls in (SmolVLAAdapter, PI05Adapter):
        with pytest.raises(UserError, match="use one of"):
            cls(attention="flash")
