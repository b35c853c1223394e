"""A tiny FastWAM built offline from LeRobot's own classes, for CPU tests and demos.

``FastWAMPolicy.__init__`` downloads the Wan2.2 VAE and the UMT5 text encoder. This module keeps every
trainable part real (``WanVideoDiT``, ``ActionDiT``, ``MoT``, ``FastWAM``, the policy's forward and loss)
and replaces only the three frozen, downloaded components with randomly initialised tiny instances of
the same classes: a diffusers ``AutoencoderKLWan`` (48 latent channels, 16x spatial / 4x temporal, as
Wan2.2's), a transformers ``UMT5EncoderModel`` and a character-level tokenizer, wrapped by LeRobot's
``WanVideoVAE38`` / ``WanTextEncoder`` / ``WanTokenizer``. The frozen parts are seeded, so a rebuild
gives the same weights; they are also saved next to the policy (FastWAM keeps them out of its
``model.safetensors``).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

FROZEN_FILE = "afp_tiny_frozen.safetensors"
TEXT_DIM = 32


def tiny_dit_configs(action_dim: int, *, layers: int = 2, heads: int = 2, head_dim: int = 16) -> tuple[dict, dict]:
    """Video and action expert configs with FastWAM's keys at toy width (same heads/head_dim/layers)."""
    hidden = heads * head_dim
    video = {
        "patch_size": [1, 2, 2], "in_dim": 48, "hidden_dim": hidden, "ffn_dim": 2 * hidden, "freq_dim": 32,
        "text_dim": TEXT_DIM, "out_dim": 48, "num_heads": heads, "attn_head_dim": head_dim, "num_layers": layers,
        "eps": 1.0e-6, "seperated_timestep": True, "use_gradient_checkpointing": False,
        "video_attention_mask_mode": "first_frame_causal", "action_conditioned": False, "action_dim": action_dim,
        "action_group_causal_mask_mode": "group_diagonal", "fp32_attention": True,
    }
    action = {
        "action_dim": action_dim, "hidden_dim": hidden, "ffn_dim": 2 * hidden, "num_heads": heads,
        "attn_head_dim": head_dim, "num_layers": layers, "text_dim": TEXT_DIM, "freq_dim": 32, "eps": 1.0e-6,
        "use_gradient_checkpointing": False, "fp32_attention": True,
    }
    return video, action


def tiny_policy_overrides(action_dim: int, proprio_dim: int | None) -> dict[str, Any]:
    """FastWAMConfig fields for the tiny build: 2 cameras at 128 x 128 -> a 4 x 8 first-frame token grid."""
    video, action = tiny_dit_configs(action_dim)
    return {
        "action_dim": action_dim, "proprio_dim": proprio_dim, "action_horizon": 4, "n_action_steps": 4,
        "num_video_frames": 5, "action_video_freq_ratio": 1, "image_size": (128, 256), "context_len": 96,
        "tokenizer_max_len": 96, "base_model_id": None, "torch_dtype": "float32", "device": "cpu",
        "video_dit_config": video, "action_dit_config": action, "num_inference_steps": 2,
    }


@functools.lru_cache(maxsize=1)
def tokenizer_dir() -> str:
    """A folder holding the character-level tokenizer (``WanTokenizer`` loads tokenizers by path)."""
    from afp.kit.tiny_text import make_tiny_tokenizer

    root = Path(tempfile.mkdtemp(prefix="afp-tiny-tokenizer-"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    make_tiny_tokenizer().save_pretrained(root)
    return str(root)


def tiny_frozen_parts(device: str = "cpu", seed: int = 1234) -> tuple[Any, Any, Any]:
    """Seeded tiny ``WanVideoVAE38``, ``WanTextEncoder`` and ``WanTokenizer`` (no download)."""
    from diffusers import AutoencoderKLWan
    from lerobot.policies.fastwam.wan.adapters import WanVideoVAE38
    from lerobot.policies.fastwam.wan.components import WanTextEncoder, build_wan_tokenizer
    from transformers import UMT5Config, UMT5EncoderModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vae = AutoencoderKLWan(
            base_dim=8, z_dim=48, dim_mult=[1, 2, 2, 2], num_res_blocks=1, attn_scales=[],
            temperal_downsample=[False, True, True], is_residual=True, patch_size=2, in_channels=12,
            out_channels=12, scale_factor_spatial=16, scale_factor_temporal=4,
            latents_mean=[0.0] * 48, latents_std=[1.0] * 48,
        )
        text = UMT5EncoderModel(UMT5Config(vocab_size=384, d_model=TEXT_DIM, d_kv=8, d_ff=64, num_layers=1,
                                           num_heads=4, relative_attention_num_buckets=8))
    tokenizer = build_wan_tokenizer(model_id=tokenizer_dir(), tokenizer_max_len=96)
    return (WanVideoVAE38(dtype=torch.float32, device=device, pretrained=vae),
            WanTextEncoder(dtype=torch.float32, device=device, pretrained=text), tokenizer)


DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def dtype_from_name(name: str) -> torch.dtype:
    """FastWAMConfig.torch_dtype as a torch dtype (the names FastWAM accepts)."""
    if name not in DTYPES:
        raise ValueError(f"FastWAM torch_dtype must be one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def tiny_policy_class() -> type:
    """``FastWAMPolicy`` whose core-model builder uses the tiny frozen parts instead of downloading."""
    from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy
    from lerobot.policies.fastwam.wan import ActionDiT, FastWAM, MoT, WanVideoDiT

    class TinyFastWAMPolicy(FastWAMPolicy):
        """LeRobot's FastWAM policy; only the downloaded, frozen VAE/text encoder/tokenizer are tiny."""

        def _build_core_model(self, config: Any) -> Any:
            dtype = dtype_from_name(config.torch_dtype)
            video_expert = WanVideoDiT(**config.video_dit_config).to(device=config.device, dtype=dtype)
            action_expert = ActionDiT(**config.action_dit_config).to(device=config.device, dtype=dtype)
            mot = MoT(mixtures={"video": video_expert, "action": action_expert},
                      mot_checkpoint_mixed_attn=config.mot_checkpoint_mixed_attn)
            vae, text_encoder, tokenizer = tiny_frozen_parts(config.device)
            return FastWAM(
                video_expert=video_expert, action_expert=action_expert, mot=mot, vae=vae,
                text_encoder=text_encoder, tokenizer=tokenizer, text_dim=int(config.video_dit_config["text_dim"]),
                proprio_dim=config.proprio_dim, device=config.device, torch_dtype=dtype,
                video_train_shift=float(config.video_scheduler["train_shift"]),
                video_infer_shift=float(config.video_scheduler["infer_shift"]),
                video_num_train_timesteps=int(config.video_scheduler["num_train_timesteps"]),
                action_train_shift=float(config.action_scheduler["train_shift"]),
                action_infer_shift=float(config.action_scheduler["infer_shift"]),
                action_num_train_timesteps=int(config.action_scheduler["num_train_timesteps"]),
                loss_lambda_video=float(config.loss["lambda_video"]),
                loss_lambda_action=float(config.loss["lambda_action"]),
            )

    return TinyFastWAMPolicy


def save_frozen_parts(policy: Any, path: str | Path) -> None:
    """Write the tiny VAE and text encoder weights (FastWAM leaves them out of ``model.safetensors``).

    UMT5 ties its token embeddings (``shared`` and ``encoder.embed_tokens``); safetensors refuses shared
    storage, so every tensor is cloned.
    """
    from safetensors.torch import save_file

    state = {f"vae.{k}": v.detach().cpu().clone().contiguous() for k, v in policy.model.vae.state_dict().items()}
    state.update({f"text_encoder.{k}": v.detach().cpu().clone().contiguous()
                  for k, v in policy.model.text_encoder.state_dict().items()})
    save_file(state, str(Path(path) / FROZEN_FILE))


def load_frozen_parts(policy: Any, path: str | Path) -> None:
    from safetensors.torch import load_file

    state = load_file(str(Path(path) / FROZEN_FILE))
    for name in ("vae", "text_encoder"):
        part = {k[len(name) + 1 :]: v for k, v in state.items() if k.startswith(name + ".")}
        getattr(policy.model, name).load_state_dict(part, strict=True)
