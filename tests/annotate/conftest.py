"""Fixtures for the annotate tests: synthetic episodes on disk, and tiny randomly initialised SAM 2 folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from afp.annotate.synthetic import SyntheticEpisode, make_episode, write_frames


@pytest.fixture(scope="session")
def episode() -> SyntheticEpisode:
    return make_episode(16, (72, 96), seed=0)


@pytest.fixture()
def frames_dir(tmp_path: Path, episode: SyntheticEpisode) -> Path:
    folder = tmp_path / "kitchen" / "ep_000"
    write_frames(episode, folder)
    return folder


def _tiny_vision(image_size: int, hidden: int) -> dict:
    # Hiera with 4 stages; the global-attention block must not be a stage's first (query-pooling) block.
    return dict(
        backbone_config=dict(hidden_size=8, num_attention_heads=1, image_size=[image_size, image_size],
                             blocks_per_stage=[1, 1, 2, 1], embed_dim_per_stage=[8, 16, 32, 64],
                             num_attention_heads_per_stage=[1, 1, 1, 1], window_size_per_stage=[4, 4, 4, 4],
                             global_attention_blocks=[3], window_positional_embedding_background_size=[4, 4]),
        backbone_channel_list=[64, 32, 16, 8],
        backbone_feature_sizes=[[image_size // 4] * 2, [image_size // 8] * 2, [image_size // 16] * 2],
        fpn_hidden_size=hidden,
    )


@pytest.fixture(scope="session")
def tiny_sam2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``Sam2Model`` (random weights, ~120k parameters) saved like a downloaded checkpoint."""
    import torch
    from transformers import Sam2Config, Sam2ImageProcessor, Sam2Model, Sam2Processor

    torch.manual_seed(0)
    cfg = Sam2Config(vision_config=_tiny_vision(128, 32),
                     prompt_encoder_config=dict(hidden_size=32, image_size=128, patch_size=16),
                     mask_decoder_config=dict(hidden_size=32, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32))
    path = tmp_path_factory.mktemp("tiny_sam2")
    Sam2Model(cfg).save_pretrained(path)
    Sam2Processor(image_processor=Sam2ImageProcessor(size={"height": 128, "width": 128})).save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_sam2_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ``Sam2VideoModel`` with random weights (~1M parameters).

    transformers 5.5 quirks: a dict ``mask_decoder_config`` is built as a prompt-encoder config (pass the
    object), memory attention's key/value width is fixed at 64, and the object-pointer split needs the
    hidden size to be a multiple of the memory width larger than it, hence 128.
    """
    import torch
    from transformers import (
        Sam2ImageProcessor,
        Sam2VideoConfig,
        Sam2VideoModel,
        Sam2VideoProcessor,
        Sam2VideoVideoProcessor,
    )
    from transformers.models.sam2_video.configuration_sam2_video import Sam2VideoMaskDecoderConfig

    torch.manual_seed(0)
    cfg = Sam2VideoConfig(
        vision_config=_tiny_vision(128, 128),
        prompt_encoder_config=dict(hidden_size=128, image_size=128, patch_size=16),
        mask_decoder_config=Sam2VideoMaskDecoderConfig(hidden_size=128, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        image_size=128, num_maskmem=3, memory_attention_hidden_size=128, memory_attention_num_layers=1,
        memory_attention_feed_forward_hidden_size=64, memory_attention_rope_feat_sizes=[8, 8],
        memory_encoder_hidden_size=128, memory_encoder_output_channels=64, mask_downsampler_embed_dim=128,
        memory_fuser_embed_dim=128, memory_fuser_intermediate_dim=64, max_object_pointers_in_encoder=4,
    )
    path = tmp_path_factory.mktemp("tiny_sam2_video")
    Sam2VideoModel(cfg).save_pretrained(path)
    Sam2VideoProcessor(image_processor=Sam2ImageProcessor(size={"height": 128, "width": 128}),
                       video_processor=Sam2VideoVideoProcessor(size={"height": 128, "width": 128})).save_pretrained(path)
    return path
