"""VMFormer's two temporal modules: a recurrent update on features and a summary over queries.

Both see a window of ``T`` frames at once and reset at the window's start, so a window is processed
the same way wherever it sits in an episode (prediction over long episodes stays window-parallel).
"""

from __future__ import annotations

import torch
from torch import nn


class FeatureTemporal(nn.Module):
    """Recurrence on half the channels of a feature map: ``h_t = tanh(W1 h_{t-1} + W2 r_t)``.

    The channels are split ``[a | r]``; ``a`` passes through untouched (per-frame detail) and ``r`` is
    replaced by the recurrent state ``h_t`` (what persists across frames). ``W1`` and ``W2`` are 1x1
    convolutions; ``W1`` has no bias because ``h_0 = 0``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        if channels % 2:
            raise ValueError(f"FeatureTemporal needs an even channel count, got {channels}")
        half = channels // 2
        self.half = half
        self.w_state = nn.Conv2d(half, half, 1, bias=False)
        self.w_input = nn.Conv2d(half, half, 1)

    def forward(self, x: torch.Tensor, num_frames: int) -> torch.Tensor:
        """``x [B*T, C, H, W]`` (frames of one window consecutive) -> same shape."""
        bt, c, h, w = x.shape
        if bt % num_frames:
            raise ValueError(f"batch of {bt} frames is not a multiple of T={num_frames}")
        x = x.view(bt // num_frames, num_frames, c, h, w)
        a, r = x[:, :, : self.half], x[:, :, self.half :]
        drive = self.w_input(r.flatten(0, 1)).view_as(r)
        states = []
        state = torch.tanh(drive[:, 0])
        states.append(state)
        for t in range(1, num_frames):
            state = torch.tanh(self.w_state(state) + drive[:, t])
            states.append(state)
        out = torch.cat([a, torch.stack(states, 1)], dim=2)
        return out.view(bt, c, h, w)


class QueryTemporal(nn.Module):
    """Each query's softmax-weighted summary over the ``T`` frames, added back to every frame.

    ``mode="scalar"``: one weight per frame from ``Linear(C -> 1)`` (VMFormer); ``"vector"``: a weight
    per channel from ``Linear(C -> C)``, softmax over frames channel-wise.
    """

    def __init__(self, channels: int, mode: str = "scalar") -> None:
        super().__init__()
        if mode not in ("scalar", "vector"):
            raise ValueError(f"QueryTemporal mode must be 'scalar' or 'vector', got {mode!r}")
        # No bias: a term shared by all frames cancels in the softmax over T (it would never learn).
        self.score = nn.Linear(channels, 1 if mode == "scalar" else channels, bias=False)

    def forward(self, q: torch.Tensor, num_frames: int) -> torch.Tensor:
        """``q [B*T, Nq, C]`` -> the summary ``[B*T, Nq, C]`` (to be added to ``q``)."""
        bt, nq, c = q.shape
        qt = q.view(bt // num_frames, num_frames, nq, c)
        w = self.score(qt).softmax(dim=1)
        summary = (w * qt).sum(dim=1, keepdim=True)
        return summary.expand_as(qt).reshape(bt, nq, c)
