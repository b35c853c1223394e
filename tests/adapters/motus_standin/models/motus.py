"""Stand-in for Motus's models/motus.py (see ../README.md): ``MotusConfig``, ``Motus``, same names and calls."""

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

BAK_ROOT = str((Path(__file__).parent.parent / "bak").resolve())
if BAK_ROOT not in sys.path:
    sys.path.insert(0, BAK_ROOT)

from wan.modules.model import sinusoidal_embedding_1d  # noqa: E402

from .action_expert import ActionExpert, ActionExpertConfig  # noqa: E402
from .und_expert import UndExpert, UndExpertConfig  # noqa: E402
from .wan_model import WanVideoModel  # noqa: E402


@dataclass
class MotusConfig:
    wan_checkpoint_path: str = ""
    vae_path: str = ""
    wan_config_path: str = ""
    video_precision: str = "bfloat16"
    vlm_checkpoint_path: str = ""
    und_expert_hidden_size: int = 512
    und_expert_ffn_dim_multiplier: int = 4
    und_expert_norm_eps: float = 1e-5
    und_layers_to_extract: List[int] = None
    vlm_adapter_input_dim: int = 2048
    vlm_adapter_projector_type: str = "mlp3x_silu"
    num_layers: int = 30
    action_state_dim: int = 14
    action_dim: int = 14
    action_expert_dim: int = 1024
    action_expert_ffn_dim_multiplier: int = 4
    action_expert_norm_eps: float = 1e-6
    global_downsample_rate: int = 3
    video_action_freq_ratio: int = 4
    num_video_frames: int = 4
    video_height: int = 512
    video_width: int = 512
    batch_size: int = 8
    activation_checkpointing: bool = False
    activation_checkpointing_use_reentrant: bool = False
    training_mode: str = "finetune"
    video_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    load_pretrained_backbones: Optional[bool] = None
    time_distribution: Optional[Dict[str, Any]] = None
    extended_chunkwise_enabled: bool = False

    def __post_init__(self):
        self.action_chunk_size = self.num_video_frames * self.video_action_freq_ratio
        if self.und_layers_to_extract is None:
            self.und_layers_to_extract = list(range(self.num_layers))


class Motus(nn.Module):
    def __init__(self, config: MotusConfig):
        super().__init__()
        from transformers import Qwen3VLForConditionalGeneration

        self.config = config
        self.dtype = getattr(torch, config.video_precision)
        load = True if config.load_pretrained_backbones is None else bool(config.load_pretrained_backbones)
        if load:
            self.video_model = WanVideoModel.from_pretrained(config.wan_checkpoint_path, config.vae_path,
                                                             config.wan_config_path, config.video_precision)
        else:
            self.video_model = WanVideoModel.from_config(config.wan_config_path, config.vae_path,
                                                         precision=config.video_precision)
        if load:
            self.vlm_model = Qwen3VLForConditionalGeneration.from_pretrained(config.vlm_checkpoint_path, dtype=self.dtype)
        else:  # as Motus: the architecture from the folder's config, random weights
            from transformers import AutoConfig

            vlm_cfg = AutoConfig.from_pretrained(config.vlm_checkpoint_path)
            self.vlm_model = Qwen3VLForConditionalGeneration._from_config(vlm_cfg, torch_dtype=self.dtype)
        self.vlm_model.requires_grad_(False)
        wan = self.video_model.wan_model
        wan_config = {"dim": wan.config.dim, "num_heads": wan.config.num_heads,
                      "head_dim": wan.config.dim // wan.config.num_heads}
        text = self.vlm_model.config.text_config
        vlm_config = {"hidden_size": text.hidden_size, "num_attention_heads": text.num_attention_heads}
        finetune = config.training_mode != "pretrain"
        self.action_expert = ActionExpert(ActionExpertConfig(
            dim=config.action_expert_dim, ffn_dim=config.action_expert_dim * config.action_expert_ffn_dim_multiplier,
            num_layers=config.num_layers, state_dim=config.action_state_dim, action_dim=config.action_dim,
            chunk_size=config.action_chunk_size + int(finetune), num_registers=4 if finetune else 0,
            video_feature_dim=wan.config.dim, eps=config.action_expert_norm_eps, training_mode=config.training_mode,
            freq_dim=wan.freq_dim), wan_config)
        self.und_expert = UndExpert(UndExpertConfig(
            dim=config.und_expert_hidden_size,
            ffn_dim=config.und_expert_hidden_size * config.und_expert_ffn_dim_multiplier, num_layers=config.num_layers,
            vlm_input_dim=config.vlm_adapter_input_dim, eps=config.und_expert_norm_eps), wan_config, vlm_config)
        self.device = next(self.video_model.parameters()).device
        lat = (1 + config.num_video_frames // 4, config.video_height // 32, config.video_width // 32)
        self.grid_sizes = torch.tensor(lat, dtype=torch.long).unsqueeze(0).expand(config.batch_size, -1)

    def load_checkpoint(self, path: str, strict: bool = True) -> Dict:
        p = Path(path)
        if p.is_dir():
            p = p / "mp_rank_00_model_states.pt"
            if not p.exists():
                raise FileNotFoundError(f"Checkpoint file not found: {p}")
        checkpoint = torch.load(p, map_location="cpu")
        self.load_state_dict(checkpoint["module"], strict=strict)
        return {k: v for k, v in checkpoint.items() if k not in ("module", "config")}

    # -- the MoT layer, as VideoModule.process_joint_attention + FFNs -------------------------
    def _layer(self, i, v, a, u, v_par, a_par, context, grid_sizes, attn_mask=None):
        wb = self.video_model.wan_model.blocks[i]
        ab, ub = self.action_expert.blocks[i], self.und_expert.blocks[i]
        vm = (wb.modulation.unsqueeze(0) + v_par).chunk(6, dim=2)
        am = (ab.modulation.unsqueeze(0) + a_par).chunk(6, dim=2)
        nv = wb.norm1(v).float() * (1 + vm[1].squeeze(2)) + vm[0].squeeze(2)
        na = ab.norm1(a) * (1 + am[1].squeeze(2)) + am[0].squeeze(2)
        b, lv, c = nv.shape
        n = self.video_model.wan_model.num_heads
        d = c // n
        aq, ak, av = torch.einsum("BTD,KNDE->KBTNE", na, ab.wan_action_qkv)
        la = na.shape[1]
        aq = ab.wan_action_norm_q(aq.flatten(-2)).view(b, la, n, d)
        ak = ab.wan_action_norm_k(ak.flatten(-2)).view(b, la, n, d)
        nu = ub.norm1(u)
        lu = nu.shape[1]
        uq, uk, uv = torch.einsum("BTD,KNDE->KBTNE", nu, ub.wan_und_qkv)
        uq = ub.wan_und_norm_q(uq.flatten(-2)).view(b, lu, n, d)
        uk = ub.wan_und_norm_k(uk.flatten(-2)).view(b, lu, n, d)
        seq_lens = torch.full((b,), lv + la + lu, dtype=torch.long, device=v.device)
        y, a_out, u_out = wb.self_attn(nv, seq_lens, grid_sizes, self.video_model.wan_model.freqs,
                                       action_q=aq, action_k=ak, action_v=av, und_q=uq, und_k=uk, und_v=uv,
                                       attn_mask=attn_mask)
        v = v + y * vm[2].squeeze(2)
        a = a + ab.wan_action_o(a_out.flatten(2)) * am[2].squeeze(2)
        u = u + ub.wan_und_o(u_out.flatten(2))
        v = v + wb.cross_attn(wb.norm3(v), context, None)
        v = v + wb.ffn(wb.norm2(v).float() * (1 + vm[4].squeeze(2)) + vm[3].squeeze(2)) * vm[5].squeeze(2)
        a = a + ab.ffn(ab.norm2(a).float() * (1 + am[4].squeeze(2)) + am[3].squeeze(2)) * am[5].squeeze(2)
        u = u + ub.ffn(ub.norm2(u))
        return v, a, u

    def _time(self, embedding, projection, dim, t, seq_len):
        t = t.unsqueeze(1).expand(t.shape[0], seq_len)
        e = embedding(sinusoidal_embedding_1d(self.video_model.wan_model.freq_dim, t.flatten())
                      .unflatten(0, t.shape).float())
        return e, projection(e).unflatten(2, (6, dim))

    def training_step(self, first_frame, video_frames, state=None, actions=None, language_embeddings=None,
                      vlm_inputs=None, return_dict=True):
        b = video_frames.shape[0]
        wan = self.video_model.wan_model
        full = torch.cat([(first_frame * 2 - 1).unsqueeze(2), (video_frames * 2 - 1).permute(0, 2, 1, 3, 4)], dim=2)
        with torch.no_grad():
            clean = self.video_model.encode_video(full.to(self.dtype))
            cond = self.video_model.encode_video(full[:, :, :1].to(self.dtype))
        sigma = torch.rand(b, device=clean.device)  # Motus: FlowMatchScheduler(shift=5) timesteps
        noise = torch.randn_like(clean)
        noisy = clean * (1 - sigma.view(b, 1, 1, 1, 1)) + noise * sigma.view(b, 1, 1, 1, 1)
        noisy[:, :, 0:1] = cond
        target = noise - clean
        target[:, :, 0:1] = 0
        v = wan.patch_embedding(noisy).flatten(2).transpose(1, 2)
        f, h, w = noisy.shape[2], noisy.shape[3] // 2, noisy.shape[4] // 2
        grid_sizes = torch.tensor([[f, h, w]] * b, dtype=torch.long)

        sigma_a = torch.rand(b, device=clean.device)
        noise_a = torch.randn_like(actions)
        noisy_a = actions * (1 - sigma_a.view(b, 1, 1)) + noise_a * sigma_a.view(b, 1, 1)
        ae = self.action_expert
        registers = ae.registers.expand(b, -1, -1) if ae.registers is not None else None
        state_tokens = None if self.config.training_mode == "pretrain" else state.unsqueeze(1).to(self.dtype)
        a = ae.input_encoder(state_tokens, noisy_a, registers)

        vlm_out = self.vlm_model(**vlm_inputs, output_hidden_states=True, use_cache=False)
        u = self.und_expert.vlm_adapter(vlm_out.hidden_states[-1].detach())

        v_emb, v_par = self._time(wan.time_embedding, wan.time_projection, wan.dim, sigma * 1000, v.shape[1])
        a_emb, a_par = self._time(ae.time_embedding, ae.time_projection, ae.config.dim, sigma_a * 1000, a.shape[1])
        context = wan.text_embedding(language_embeddings)
        for i in range(self.config.num_layers):
            v, a, u = self._layer(i, v, a, u, v_par, a_par, context, grid_sizes)
        video_pred = torch.stack(wan.unpatchify(wan.head(v, v_emb), grid_sizes))
        video_pred[:, :, 0:1] = 0
        video_loss = F.mse_loss(video_pred, target)
        pred = ae.decoder(a, a_emb)
        up = pred.shape[1] - ae.config.num_registers
        pred = pred[:, :up] if self.config.training_mode == "pretrain" else pred[:, 1:up]
        action_loss = F.mse_loss(pred, noise_a - actions)
        total = self.config.video_loss_weight * video_loss + self.config.action_loss_weight * action_loss
        if return_dict:
            return {"total_loss": total, "video_loss": video_loss, "action_loss": action_loss,
                    "video_timestep_mean": sigma.mean().item(), "action_timestep_mean": sigma_a.mean().item()}
