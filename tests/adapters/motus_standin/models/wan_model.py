"""Stand-in for Motus's models/wan_model.py: ``WanVideoModel`` (Wan2.2 TI2V DiT + VAE) from a config folder."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.nn as nn
from wan.modules.model import WanSelfAttention

from afp_adapters.motus.tiny import TinyVideoVAE, WanCrossAttention, WanHead, _ffn, rope_frequencies

WEIGHTS = "wan_tiny.pt"


class WanAttentionBlock(nn.Module):
    def __init__(self, dim, num_heads, ffn_dim):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attn = WanSelfAttention(dim, num_heads)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.cross_attn = WanCrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = _ffn(dim, ffn_dim // dim)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)


class WanModel(nn.Module):
    def __init__(self, dim, num_heads, num_layers, ffn_dim, freq_dim, text_dim, in_dim=48, text_len=512):
        super().__init__()
        self.config = SimpleNamespace(dim=dim, num_heads=num_heads)
        self.dim, self.num_heads, self.freq_dim, self.text_len, self.z_dim = dim, num_heads, freq_dim, text_len, in_dim
        self.patch_size = (1, 2, 2)
        self.patch_embedding = nn.Conv3d(in_dim, dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.text_embedding = nn.Sequential(nn.Linear(text_dim, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim))
        self.time_embedding = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.blocks = nn.ModuleList(WanAttentionBlock(dim, num_heads, ffn_dim) for _ in range(num_layers))
        self.head = WanHead(dim, in_dim * math.prod(self.patch_size))
        self.register_buffer("freqs", rope_frequencies(dim // num_heads), persistent=False)

    def unpatchify(self, x, grid_sizes):
        out = []
        for u, (f, h, w) in zip(x, grid_sizes.tolist()):
            u = u[: f * h * w].view(f, h, w, 1, 2, 2, self.z_dim)
            out.append(torch.einsum("fhwpqrc->cfphqwr", u).reshape(self.z_dim, f, h * 2, w * 2))
        return out


class WanVideoModel(nn.Module):
    def __init__(self, wan_model, vae, precision):
        super().__init__()
        self.wan_model, self.vae = wan_model, vae
        self.vae.requires_grad_(False)
        self.precision = getattr(torch, precision)

    @classmethod
    def from_config(cls, config_path, vae_path=None, device="cpu", precision="float32"):
        cfg = json.loads((Path(config_path) / "config.json").read_text())
        return cls(WanModel(**cfg), TinyVideoVAE(cfg.get("in_dim", 48)), precision)

    @classmethod
    def from_pretrained(cls, checkpoint_path, vae_path=None, config_path=None, precision="float32"):
        model = cls.from_config(config_path or checkpoint_path, vae_path, precision=precision)
        model.load_state_dict(torch.load(Path(checkpoint_path) / WEIGHTS, map_location="cpu"))
        return model

    def encode_video(self, video):
        return self.vae.encode(video)
