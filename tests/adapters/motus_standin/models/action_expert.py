"""Stand-in for Motus's models/action_expert.py: tokens [state, actions, registers], AdaLN on flow time."""

from dataclasses import dataclass

import torch
import torch.nn as nn

from afp_adapters.motus.tiny import ActionExpertBlock


@dataclass
class ActionExpertConfig:
    dim: int = 1024
    ffn_dim: int = 4096
    num_layers: int = 30
    state_dim: int = 14
    action_dim: int = 14
    chunk_size: int = 17
    num_registers: int = 4
    video_feature_dim: int = 3072
    causal: bool = False
    eps: float = 1e-6
    training_mode: str = "finetune"
    freq_dim: int = 256


class InputEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.state_encoder = nn.Linear(cfg.state_dim, cfg.dim)
        self.action_encoder = nn.Linear(cfg.action_dim, cfg.dim)
        self.pos_embedding = nn.Parameter(torch.randn(cfg.chunk_size + cfg.num_registers, cfg.dim) * 0.02)

    def forward(self, state_tokens, actions, registers):
        parts = ([] if state_tokens is None else [self.state_encoder(state_tokens)]) + [self.action_encoder(actions)]
        if registers is not None:
            parts.append(registers)
        return torch.cat(parts, dim=1) + self.pos_embedding


class ActionDecoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.dim)
        self.out = nn.Linear(cfg.dim, cfg.action_dim)

    def forward(self, tokens, time_emb):
        return self.out(self.norm(tokens))


class ActionExpert(nn.Module):
    def __init__(self, config, wan_config):
        super().__init__()
        self.config, self.freq_dim = config, config.freq_dim
        d = config.dim
        self.input_encoder = InputEncoder(config)
        self.registers = nn.Parameter(torch.randn(1, config.num_registers, d) * 0.02) if config.num_registers else None
        self.time_embedding = nn.Sequential(nn.Linear(config.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList(ActionExpertBlock(d, wan_config["num_heads"], wan_config["head_dim"])
                                    for _ in range(config.num_layers))
        self.decoder = ActionDecoder(config)


def get_1d_sincos_pos_embed_from_grid(dim, positions):
    from afp_adapters.motus.tiny import timestep_embedding

    return timestep_embedding(dim, positions.float())
