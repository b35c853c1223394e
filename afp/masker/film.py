"""FiLM text conditioning of the decoded queries: ``Q~ = Q + c * (gamma * Q + beta)``.

``gamma = tanh(.)`` lies in [-1, 1], ``beta`` is free, the gate ``c = sigmoid(.)`` lies in [0, 1] and
is scaled by ``0.2 + 0.8 * has_text`` so an episode without an instruction (default prompt) moves the
queries less. ``gamma`` and ``beta`` start at zero, so an untrained adapter is the identity and a
pretrained visual masker is not disturbed when language is switched on.
"""

from __future__ import annotations

import torch
from torch import nn


class FiLMAdapter(nn.Module):
    def __init__(self, text_dim: int, channels: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(nn.Linear(text_dim, channels), nn.LayerNorm(channels), nn.GELU())
        self.gamma = nn.Linear(channels, channels)
        self.beta = nn.Linear(channels, channels)
        self.gate = nn.Linear(channels, 1)
        for layer in (self.gamma, self.beta):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, q: torch.Tensor, text: torch.Tensor, has_text: torch.Tensor) -> torch.Tensor:
        """``q [N, Nq, C]``, ``text [N, text_dim]``, ``has_text [N]`` (0/1) -> ``[N, Nq, C]``."""
        h = self.embed(text)
        gamma = torch.tanh(self.gamma(h))[:, None]
        beta = self.beta(h)[:, None]
        gate = torch.sigmoid(self.gate(h)) * (0.2 + 0.8 * has_text.to(h.dtype)[:, None])
        return q + gate[:, None] * (gamma * q + beta)
