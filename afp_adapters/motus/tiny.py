"""A tiny Motus, structurally faithful to thu-ml/Motus's module layout, for CPU tests.

Motus is a Mixture-of-Transformers "UniDiffuser" with three experts that meet in one joint attention per
layer: a Wan2.2 video DiT over VAE latents, an action expert over ``[state, actions, registers]`` tokens
and an understanding expert over a frozen VLM's last hidden states. Per layer, the video block's
``self_attn`` is called as ``self_attn(x, seq_lens, grid_sizes, freqs, action_q=, action_k=, action_v=,
und_q=, und_k=, und_v=, attn_mask=)``: it computes the video q/k (RMS-normed, then 3-D RoPE), concatenates
``[video | action | und]`` and runs flash attention; action and understanding q/k arrive already projected
and normed by their experts (``wan_action_qkv`` / ``wan_und_qkv`` einsum weights) and get no RoPE.

This module rebuilds that at toy width, with the same attribute names (``video_model.wan_model.blocks[i]
.self_attn.{q,k,v,o,norm_q,norm_k}``, ``action_expert.blocks[i].{wan_action_qkv, wan_action_norm_q,
wan_action_norm_k, wan_action_o}``, ``und_expert.blocks[i].{wan_und_qkv, ...}``, ``vlm_model``,
``config``) and the ``training_step(first_frame, video_frames, state, actions, language_embeddings,
vlm_inputs)`` contract. Simplifications, none of which touch what afp reads: SDPA stands in for flash
attention (CPU), the frozen Wan2.2 VAE is a small frozen convolutional encoder with the same 16x spatial /
4x causal temporal compression and 48 channels, the frozen VLM is a tiny transformers Llama over the
instruction, and the (pre-encoded, frozen) T5 embeddings are that VLM's token embeddings.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class TinyMotusConfig:
    """MotusConfig's structural fields at toy sizes (the real one: 30 layers, 24 heads x 128, 384 x 320)."""

    video_height: int = 192
    video_width: int = 320
    num_video_frames: int = 4
    video_action_freq_ratio: int = 1
    action_state_dim: int = 2
    action_dim: int = 2
    num_layers: int = 2
    num_heads: int = 2
    head_dim: int = 16
    action_expert_dim: int = 24
    und_expert_hidden_size: int = 24
    vlm_dim: int = 32
    num_registers: int = 4
    freq_dim: int = 32
    vocab_size: int = 384
    video_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def video_dim(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def action_chunk_size(self) -> int:
        return self.num_video_frames * self.video_action_freq_ratio

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------------------
class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x) * self.weight


def timestep_embedding(dim: int, t: torch.Tensor) -> torch.Tensor:
    """Sinusoidal embedding of (possibly fractional) timesteps, ``[..., dim]``."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64, device=t.device) / half)
    args = t.to(torch.float64).unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1).float()


def rope_frequencies(head_dim: int, max_len: int = 256) -> torch.Tensor:
    """Complex rotary frequencies for 3-D (frame, row, col) RoPE, split as Wan splits the head dimension."""
    pairs = head_dim // 2
    split = [pairs - 2 * (pairs // 3), pairs // 3, pairs // 3]
    tables = []
    for n in split:
        inv = 1.0 / torch.pow(10000.0, torch.arange(0, 2 * n, 2, dtype=torch.float64) / (2 * n))
        angles = torch.outer(torch.arange(max_len, dtype=torch.float64), inv)
        tables.append(torch.polar(torch.ones_like(angles), angles))
    return torch.cat(tables, dim=1)  # [max_len, pairs]


def rope_apply(x: torch.Tensor, grid_sizes: torch.Tensor, freqs: torch.Tensor) -> torch.Tensor:
    """Rotate ``x`` ``[B, S, n, d]`` whose first ``f*h*w`` tokens form a (frame, row, col) grid."""
    b, s, n, d = x.shape
    pairs = d // 2
    split = [pairs - 2 * (pairs // 3), pairs // 3, pairs // 3]
    ff, fh, fw = freqs.to(x.device).split(split, dim=1)
    out = []
    for i, (f, h, w) in enumerate(grid_sizes.tolist()):
        length = f * h * w
        rot = torch.cat([
            ff[:f].view(f, 1, 1, -1).expand(f, h, w, -1),
            fh[:h].view(1, h, 1, -1).expand(f, h, w, -1),
            fw[:w].view(1, 1, w, -1).expand(f, h, w, -1),
        ], dim=-1).reshape(length, 1, pairs)
        xi = torch.view_as_complex(x[i, :length].to(torch.float64).reshape(length, n, pairs, 2))
        xi = torch.view_as_real(xi * rot).flatten(2)
        out.append(torch.cat([xi, x[i, length:].to(torch.float64)]))
    return torch.stack(out).to(x.dtype)


def _ffn(dim: int, mult: int = 2) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, mult * dim), nn.GELU(approximate="tanh"), nn.Linear(mult * dim, dim))


# --------------------------------------------------------------------------------------------------
# Video expert (Wan2.2 DiT)
# --------------------------------------------------------------------------------------------------
class WanAttentionProjections(nn.Module):
    """What Wan's self- and cross-attention share: q/k/v/o projections and RMS norms on q and k."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_q, self.norm_k = RMSNorm(dim), RMSNorm(dim)


class WanSelfAttention(WanAttentionProjections):
    """Wan self-attention with Motus's trimodal MoT forward over ``[video | action | und]``."""

    def forward(self, x: torch.Tensor, seq_lens: torch.Tensor, grid_sizes: torch.Tensor, freqs: torch.Tensor,
                action_q: torch.Tensor | None = None, action_k: torch.Tensor | None = None,
                action_v: torch.Tensor | None = None, und_q: torch.Tensor | None = None,
                und_k: torch.Tensor | None = None, und_v: torch.Tensor | None = None,
                attn_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        b, s = x.shape[:2]
        n, d = self.num_heads, self.head_dim
        q = rope_apply(self.norm_q(self.q(x)).view(b, s, n, d), grid_sizes, freqs)
        k = rope_apply(self.norm_k(self.k(x)).view(b, s, n, d), grid_sizes, freqs)
        v = self.v(x).view(b, s, n, d)
        qs, ks, vs, lens = [q], [k], [v], [s]
        for eq, ek, ev in ((action_q, action_k, action_v), (und_q, und_k, und_v)):
            if eq is not None:
                qs.append(eq.to(q.dtype)), ks.append(ek.to(k.dtype)), vs.append(ev.to(v.dtype))
                lens.append(eq.shape[1])
        # flash attention on GPU in Motus; SDPA computes the same softmax(q k^T / sqrt(d)) v here.
        out = F.scaled_dot_product_attention(
            torch.cat(qs, 1).transpose(1, 2), torch.cat(ks, 1).transpose(1, 2), torch.cat(vs, 1).transpose(1, 2),
            attn_mask=attn_mask,
        ).transpose(1, 2)
        parts = list(out.split(lens, dim=1))
        y = self.o(parts[0].flatten(2))
        action_out = parts[1] if action_q is not None else None
        und_out = parts[-1] if und_q is not None else None
        return y, action_out, und_out


class WanCrossAttention(WanAttentionProjections):
    def forward(self, x: torch.Tensor, context: torch.Tensor, context_lens: Any = None) -> torch.Tensor:
        b, n, d = x.shape[0], self.num_heads, self.head_dim
        q = self.norm_q(self.q(x)).view(b, -1, n, d).transpose(1, 2)
        k = self.norm_k(self.k(context)).view(b, -1, n, d).transpose(1, 2)
        v = self.v(context).view(b, -1, n, d).transpose(1, 2)
        return self.o(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2))


class WanAttentionBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attn = WanSelfAttention(dim, num_heads)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.cross_attn = WanCrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = _ffn(dim)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)


class WanHead(nn.Module):
    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.head = nn.Linear(dim, out_dim)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim**0.5)

    def forward(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        shift, scale = (self.modulation.unsqueeze(0) + e.unsqueeze(2)).chunk(2, dim=2)
        return self.head(self.norm(x) * (1 + scale.squeeze(2)) + shift.squeeze(2))


class WanModel(nn.Module):
    """The Wan2.2 TI2V DiT: 48-channel latents, (1, 2, 2) patches, AdaLN blocks, head + unpatchify."""

    def __init__(self, cfg: TinyMotusConfig, z_dim: int = 48) -> None:
        super().__init__()
        dim = cfg.video_dim
        self.dim, self.num_heads, self.freq_dim, self.z_dim = dim, cfg.num_heads, cfg.freq_dim, z_dim
        self.patch_size = (1, 2, 2)
        self.patch_embedding = nn.Conv3d(z_dim, dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.text_embedding = nn.Sequential(nn.Linear(cfg.vlm_dim, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim))
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.blocks = nn.ModuleList(WanAttentionBlock(dim, cfg.num_heads) for _ in range(cfg.num_layers))
        self.head = WanHead(dim, z_dim * math.prod(self.patch_size))
        self.register_buffer("freqs", rope_frequencies(cfg.head_dim), persistent=False)

    def unpatchify(self, x: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
        f, h, w = grid
        x = x.view(x.shape[0], f, h, w, 1, 2, 2, self.z_dim)
        return torch.einsum("bfhwpqrc->bcfphqwr", x).reshape(x.shape[0], self.z_dim, f, h * 2, w * 2)


class TinyVideoVAE(nn.Module):
    """Frozen stand-in for the Wan2.2 VAE: 48 channels, 16x spatial, causal 4x temporal (frame 0 alone)."""

    def __init__(self, z_dim: int = 48) -> None:
        super().__init__()
        self.z_dim = z_dim
        self.encoder = nn.Sequential(nn.PixelUnshuffle(4), nn.Conv2d(48, z_dim, 3, stride=2, padding=1), nn.SiLU(),
                                     nn.Conv2d(z_dim, z_dim, 3, stride=2, padding=1))

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        b, c, t, h, w = video.shape
        if h % 16 or w % 16:
            raise ValueError(f"video height and width must be multiples of 16, got {h}x{w}")
        if (t - 1) % 4:
            raise ValueError(f"video length must be 1 + 4k frames, got {t}")
        z = self.encoder(video.transpose(1, 2).reshape(b * t, c, h, w))
        z = z.view(b, t, self.z_dim, h // 16, w // 16).transpose(1, 2)
        if t == 1:
            return z
        rest = z[:, :, 1:].reshape(b, self.z_dim, (t - 1) // 4, 4, h // 16, w // 16).mean(dim=3)
        return torch.cat([z[:, :, :1], rest], dim=2)


class WanVideoModel(nn.Module):
    def __init__(self, cfg: TinyMotusConfig) -> None:
        super().__init__()
        self.wan_model = WanModel(cfg)
        self.vae = TinyVideoVAE()
        self.vae.requires_grad_(False)

    def encode_video(self, video: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(video)


# --------------------------------------------------------------------------------------------------
# Action and understanding experts
# --------------------------------------------------------------------------------------------------
class ActionExpertBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, head_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.wan_action_qkv = nn.Parameter(torch.randn(3, num_heads, dim, head_dim) / dim**0.5)
        self.wan_action_norm_q = RMSNorm(num_heads * head_dim)
        self.wan_action_norm_k = RMSNorm(num_heads * head_dim)
        self.wan_action_o = nn.Linear(num_heads * head_dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = _ffn(dim)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim**0.5)


class ActionExpert(nn.Module):
    """Tokens ``[state, chunk actions, registers]``; AdaLN on the flow-matching time."""

    def __init__(self, cfg: TinyMotusConfig) -> None:
        super().__init__()
        d = cfg.action_expert_dim
        self.state_encoder = nn.Linear(cfg.action_state_dim, d)
        self.input_encoder = nn.Linear(cfg.action_dim, d)
        self.registers = nn.Parameter(torch.randn(cfg.num_registers, d) * 0.02)
        self.pos_embedding = nn.Parameter(torch.randn(1 + cfg.action_chunk_size + cfg.num_registers, d) * 0.02)
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList(ActionExpertBlock(d, cfg.num_heads, cfg.head_dim) for _ in range(cfg.num_layers))
        self.decoder = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cfg.action_dim))


class UndExpertBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, head_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-5)
        self.wan_und_qkv = nn.Parameter(torch.randn(3, num_heads, dim, head_dim) / dim**0.5)
        self.wan_und_norm_q = RMSNorm(num_heads * head_dim)
        self.wan_und_norm_k = RMSNorm(num_heads * head_dim)
        self.wan_und_o = nn.Linear(num_heads * head_dim, dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-5)
        self.ffn = _ffn(dim)


class UndExpert(nn.Module):
    def __init__(self, cfg: TinyMotusConfig) -> None:
        super().__init__()
        u = cfg.und_expert_hidden_size
        self.vlm_adapter = nn.Sequential(nn.Linear(cfg.vlm_dim, u), nn.SiLU(), nn.Linear(u, u), nn.SiLU(), nn.Linear(u, u))
        self.blocks = nn.ModuleList(UndExpertBlock(u, cfg.num_heads, cfg.head_dim) for _ in range(cfg.num_layers))


def _expert_qkv(block: nn.Module, x: torch.Tensor, prefix: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    qkv = torch.einsum("BTD,KNDE->KBTNE", x, getattr(block, f"wan_{prefix}_qkv"))
    b, t, n, d = qkv.shape[1:]
    q = getattr(block, f"wan_{prefix}_norm_q")(qkv[0].flatten(-2)).view(b, t, n, d)
    k = getattr(block, f"wan_{prefix}_norm_k")(qkv[1].flatten(-2)).view(b, t, n, d)
    return q, k, qkv[2]


# --------------------------------------------------------------------------------------------------
# The whole model
# --------------------------------------------------------------------------------------------------
class TinyMotus(nn.Module):
    """Video expert + action expert + understanding expert in one joint attention per layer."""

    def __init__(self, config: TinyMotusConfig) -> None:
        super().__init__()
        from transformers import LlamaConfig, LlamaModel

        torch.manual_seed(config.seed)
        self.config = config
        self.video_model = WanVideoModel(config)
        self.action_expert = ActionExpert(config)
        self.und_expert = UndExpert(config)
        self.vlm_model = LlamaModel(LlamaConfig(
            vocab_size=config.vocab_size, hidden_size=config.vlm_dim, intermediate_size=2 * config.vlm_dim,
            num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=256,
        ))
        self.vlm_model.requires_grad_(False)  # Motus keeps its VLM frozen (and the VAE)

    # -- inputs ---------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_language(self, input_ids: torch.Tensor) -> torch.Tensor:
        """Pre-encoded, frozen text features for the video expert's cross-attention (T5's role)."""
        return self.vlm_model.get_input_embeddings()(input_ids)

    @torch.no_grad()
    def und_features(self, vlm_inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        out = self.vlm_model(input_ids=vlm_inputs["input_ids"], attention_mask=vlm_inputs.get("attention_mask"))
        return out.last_hidden_state

    def grid_sizes(self, latent: torch.Tensor) -> tuple[int, int, int]:
        return latent.shape[2], latent.shape[3] // 2, latent.shape[4] // 2

    # -- one MoT layer --------------------------------------------------------------------------
    def _layer(self, i: int, v: torch.Tensor, a: torch.Tensor, u: torch.Tensor, v_t: torch.Tensor, a_t: torch.Tensor,
               context: torch.Tensor, grid: torch.Tensor, attn_mask: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        wb = self.video_model.wan_model.blocks[i]
        ab = self.action_expert.blocks[i]
        ub = self.und_expert.blocks[i]
        vm = (wb.modulation.unsqueeze(0) + v_t).chunk(6, dim=2)  # per-token video modulation
        am = (ab.modulation + a_t).chunk(6, dim=1)  # one modulation per sample, [B, 1, D] each
        nv = wb.norm1(v) * (1 + vm[1].squeeze(2)) + vm[0].squeeze(2)
        na = ab.norm1(a) * (1 + am[1]) + am[0]
        aq, ak, av = _expert_qkv(ab, na, "action")
        uq, uk, uv = _expert_qkv(ub, ub.norm1(u), "und")
        seq_lens = torch.full((v.shape[0],), v.shape[1] + a.shape[1] + u.shape[1], dtype=torch.long, device=v.device)
        y, a_out, u_out = wb.self_attn(nv, seq_lens, grid, self.video_model.wan_model.freqs,
                                       action_q=aq, action_k=ak, action_v=av, und_q=uq, und_k=uk, und_v=uv,
                                       attn_mask=attn_mask)
        v = v + y * vm[2].squeeze(2)
        a = a + ab.wan_action_o(a_out.flatten(2)) * am[2]
        u = u + ub.wan_und_o(u_out.flatten(2))
        v = v + wb.cross_attn(wb.norm3(v), context)
        v = v + wb.ffn(wb.norm2(v) * (1 + vm[4].squeeze(2)) + vm[3].squeeze(2)) * vm[5].squeeze(2)
        a = a + ab.ffn(ab.norm2(a) * (1 + am[4]) + am[3]) * am[5]
        u = u + ub.ffn(ub.norm2(u))
        return v, a, u

    # -- training -------------------------------------------------------------------------------
    def training_step(self, first_frame: torch.Tensor, video_frames: torch.Tensor, state: torch.Tensor,
                      actions: torch.Tensor, language_embeddings: torch.Tensor, vlm_inputs: dict[str, torch.Tensor],
                      attn_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Flow matching on video latents (frame 0 kept clean, teacher forcing) and on the action chunk."""
        cfg = self.config
        wan = self.video_model.wan_model
        b = first_frame.shape[0]
        full = torch.cat([first_frame.unsqueeze(2), video_frames.transpose(1, 2)], dim=2) * 2 - 1
        clean = self.video_model.encode_video(full)
        cond = self.video_model.encode_video(full[:, :, :1])
        sigma_v = torch.rand(b, device=clean.device)
        noise_v = torch.randn_like(clean)
        noisy = clean * (1 - sigma_v.view(b, 1, 1, 1, 1)) + noise_v * sigma_v.view(b, 1, 1, 1, 1)
        noisy[:, :, :1] = cond
        target_v = noise_v - clean
        v = wan.patch_embedding(noisy).flatten(2).transpose(1, 2)
        f, h, w = self.grid_sizes(noisy)
        grid = torch.tensor([[f, h, w]] * b, dtype=torch.long, device=v.device)
        token_t = (sigma_v * 1000).view(b, 1).expand(b, f * h * w).clone()
        token_t[:, : h * w] = 0  # the clean condition frame
        t_emb = wan.time_embedding(timestep_embedding(cfg.freq_dim, token_t))
        v_t = wan.time_projection(t_emb).unflatten(2, (6, wan.dim))

        ae = self.action_expert
        sigma_a = torch.rand(b, device=clean.device)
        noise_a = torch.randn_like(actions)
        noisy_a = actions * (1 - sigma_a.view(b, 1, 1)) + noise_a * sigma_a.view(b, 1, 1)
        a = torch.cat([ae.state_encoder(state).unsqueeze(1), ae.input_encoder(noisy_a),
                       ae.registers.unsqueeze(0).expand(b, -1, -1)], dim=1) + ae.pos_embedding
        a_t = ae.time_projection(ae.time_embedding(timestep_embedding(cfg.freq_dim, sigma_a * 1000)))
        a_t = a_t.unflatten(1, (6, cfg.action_expert_dim))

        u = self.und_expert.vlm_adapter(self.und_features(vlm_inputs))
        context = wan.text_embedding(language_embeddings)
        for i in range(cfg.num_layers):
            v, a, u = self._layer(i, v, a, u, v_t, a_t, context, grid, attn_mask)

        pred_v = wan.unpatchify(wan.head(v, t_emb), (f, h, w))
        video_loss = F.mse_loss(pred_v[:, :, 1:].float(), target_v[:, :, 1:].float())
        pred_a = ae.decoder(a[:, 1 : 1 + cfg.action_chunk_size])
        action_loss = F.mse_loss(pred_a.float(), (noise_a - actions).float())
        loss = cfg.video_loss_weight * video_loss + cfg.action_loss_weight * action_loss
        return {"loss": loss, "video_loss": video_loss.detach(), "action_loss": action_loss.detach()}
