"""pi0.5 TokenGrid: (image_resolution / patch)^2 tokens per camera, centred padding as the policy fits images."""

from __future__ import annotations

import functools

import pytest
import torch
from vla_fixtures import CAMERAS, one_thread, toy_meta  # noqa: F401 (fixture)

from afp.grounding import pool_mask_to_grid
from afp_adapters.pi05.adapter import PI05Adapter

pytestmark = pytest.mark.usefixtures("one_thread")


@functools.lru_cache(maxsize=1)
def _policy() -> tuple[PI05Adapter, torch.nn.Module]:
    torch.manual_seed(0)
    adapter = PI05Adapter()
    return adapter, adapter.build_policy(toy_meta(), {"tiny": True})


def test_grid_sizes_and_offsets_match_the_prefix() -> None:
    adapter, policy = _policy()
    batch = {k: torch.rand(1, 3, 48, 48) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    assert [(v.camera, v.offset, v.rows, v.cols) for v in grid.views] == [(CAMERAS[0], 0, 4, 4), (CAMERAS[1], 16, 4, 4)]
    images, masks = policy._preprocess_images(batch)
    tokens = torch.zeros(1, 5, dtype=torch.long)
    emb, _, _ = policy.model.embed_prefix(images, masks, tokens, torch.ones(1, 5, dtype=torch.bool))
    assert emb.shape[1] == grid.n_tokens + 5  # cameras then prompt, no state token
    assert adapter.describe(policy).tokens_per_camera == {c: "4x4" for c in CAMERAS}


def test_pooled_mask_is_zero_on_centred_padding_like_the_policys_own_fit() -> None:
    adapter, policy = _policy()
    h, w = 24, 64  # -> 12x32 content inside 32x32: 10 pad rows above and below
    batch = {k: torch.ones(2, 3, h, w) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    images, _ = policy._preprocess_images(batch)
    content = torch.cat([((img[:, 0] + 1) / 2).reshape(2, 4, 8, 4, 8).mean(dim=(2, 4)).reshape(2, -1) for img in images], 1)
    pooled = pool_mask_to_grid({k: torch.ones(2, h, w) for k in CAMERAS}, grid)
    assert torch.allclose(pooled, content, atol=1e-6)
    for base in (0, 16):
        assert torch.all(pooled[:, base : base + 4] == 0) and torch.all(pooled[:, base + 12 : base + 16] == 0)
        assert torch.all(pooled[:, base + 4 : base + 12] > 0)
