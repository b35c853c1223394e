"""Capture under ``torch.compile`` with inductor (what LeRobot's ``compile_model`` uses), on a tiny SDPA layer.

The test suite runs the same check with ``backend="aot_eager"`` (tests/adapters/test_fused_capture.py); inductor's
code generation takes about two minutes on the shared 2-core CPU, too long for the suite, so it lives here.
Exit code 0 when the compiled layer's a-bar and gradients equal the eager ones.

    python scripts/check_compile_capture.py [--backend inductor] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from afp.kit import AttentionRecord, TokenGrid, ViewGrid, causal_row_mask  # noqa: E402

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
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
