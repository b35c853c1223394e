"""Capture under ``torch.compile`` with inductor (what LeRobot's ``compile_model`` uses), on a tiny SDPA layer.

The test suite runs the same check with ``backend="aot_eager"`` (tests/adapters/test_fused_capture.py); inductor's
code generation takes about two minutes on the shared 2-core CPU, too long for the suite, so it lives here.
Exit code 0 when the compiled layer's a-bar and gradients equal the eager ones.

``--flex`` (meant for a GPU, where flex attention is compiled; no GPU was lent when this was written, so it has
not run there): also checks :func:`afp.kit.flex_probe_attention` against the row probe, values and gradients,
with a boolean mask, on ``--device``.

    python scripts/check_compile_capture.py [--backend inductor] [--device cpu|cuda] [--flex]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from afp.kit import AttentionRecord, TokenGrid, ViewGrid, causal_row_mask, flex_probe_attention, probe_attention  # noqa: E402

ROWS = [5, 9, 13]


class TinyLayer(torch.nn.Module):
    """One attention layer on SDPA whose a-bar is read through the values trick in the same forward."""

    def __init__(self, width: int = 32, heads: int = 2) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = torch.nn.Linear(width, 3 * width)

    def forward(self, x: torch.Tensor, rec: AttentionRecord, mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        rec.add_qk(q, k, ROWS, 0, mask=mask, kernel="sdpa")
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask).sum()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", default="inductor")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--flex", action="store_true", help="also check the flex log-sum-exp route on --device")
    args = ap.parse_args()
    torch.manual_seed(0)
    dev = torch.device(args.device)
    layer, x = TinyLayer().to(dev), torch.randn(2, 24, 32, device=dev)
    pad = torch.ones(2, 24, dtype=torch.bool, device=dev)
    pad[1, 21:] = False
    mask = causal_row_mask(torch.arange(24, device=dev).expand(2, 24), 24, pad)
    grid = TokenGrid((ViewGrid("cam", 1, 3, 4),))
    rec, rec_c = AttentionRecord(grid), AttentionRecord(grid)
    out = layer(x, rec, mask)
    t0 = time.perf_counter()
    out_c = torch.compile(layer, backend=args.backend)(x, rec_c, mask)
    took = time.perf_counter() - t0
    g = torch.autograd.grad(out + rec.attention.square().sum(), layer.qkv.weight)[0]
    g_c = torch.autograd.grad(out_c + rec_c.attention.square().sum(), layer.qkv.weight)[0]
    d_abar = float((rec_c.attention - rec.attention).abs().max())
    d_grad = float((g - g_c).abs().max())
    ok = len(rec_c) == 1 and rec_c.attention.requires_grad and d_abar < 1e-6 and d_grad < 1e-5
    print(f"backend={args.backend} device={dev}: compile + first call {took:.1f} s, |a-bar diff| {d_abar:.2e}, "
          f"|grad diff| {d_grad:.2e} -> {'ok' if ok else 'FAILED'}")
    if args.flex:
        ok = check_flex(dev) and ok
    return 0 if ok else 1


def check_flex(dev: torch.device) -> bool:
    """flex_probe_attention vs probe_attention (float32, GQA, boolean causal + padding mask), values and gradients."""
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 8, 256, 64, generator=g).to(dev).requires_grad_()
    k = torch.randn(2, 2, 256, 64, generator=g).to(dev).requires_grad_()
    pad = torch.ones(2, 256, dtype=torch.bool, device=dev)
    pad[1, 240:] = False
    rows = torch.arange(200, 216, device=dev)
    mask = causal_row_mask(rows, 256, pad)
    cols = torch.arange(1, 129, device=dev)
    t0 = time.perf_counter()
    a = flex_probe_attention(q, k, rows, cols, mask=mask, rows_already_selected=False).attention
    took = time.perf_counter() - t0
    b = probe_attention(q, k, rows, cols, mask=mask).attention
    ga = torch.autograd.grad(a.square().sum(), (q, k))
    gb = torch.autograd.grad(b.square().sum(), (q, k))
    dv = float((a - b).abs().max())
    dg = max(float((x - y).abs().max()) for x, y in zip(ga, gb))
    ok = dv < 1e-6 and dg < 1e-6
    print(f"flex route on {dev}: first call {took:.1f} s, |a-bar diff| {dv:.2e}, |grad diff| {dg:.2e} -> "
          f"{'ok' if ok else 'FAILED'}")
    return ok


if __name__ == "__main__":
    raise SystemExit(main())
