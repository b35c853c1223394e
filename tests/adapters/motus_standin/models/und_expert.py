"""Stand-in for Motus's models/und_expert.py: an MLP adapter on the VLM's last hidden states + blocks."""

from dataclasses import dataclass

import torch.nn as nn

from afp_adapters.motus.tiny import UndExpertBlock


@dataclass
class UndExpertConfig:
    dim: int = 512
    ffn_dim: int = 2048
    num_layers: int = 30
    vlm_input_dim: int = 2048
    vlm_projector_type: str = "mlp3x_silu"
    eps: float = 1e-5


class UndExpert(nn.Module):
    def __init__(self, config, wan_config, vlm_config):
        super().__init__()
        u = config.dim
        self.config = config
        self.vlm_adapter = nn.Sequential(nn.Linear(config.vlm_input_dim, u), nn.SiLU(), nn.Linear(u, u), nn.SiLU(),
                                         nn.Linear(u, u))
        self.blocks = nn.ModuleList(UndExpertBlock(u, wan_config["num_heads"], wan_config["head_dim"])
                                    for _ in range(config.num_layers))
