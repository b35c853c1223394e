"""SmolVLA TokenGrid: raster order after pixel shuffle, offsets, and left/top padding exactly as the policy fits images."""

from __future__ import annotations

import functools

import pytest
import torch
from vla_fixtures import CAMERAS, one_thread, toy_meta  # noqa: F401 (fixture)

from afp.grounding import pool_mask_to_grid
from afp_adapters.smolvla.adapter import SmolVLAAdapter

pytestmark = pytest.mark.usefixtures("one_thread")


@functools.lru_cache(maxsize=None)
def _policy(special_tokens: bool = False) -> tuple[SmolVLAAdapter, torch.nn.Module]:
    torch.manual_seed(0)
    adapter = SmolVLAAdapter()
    return adapter, adapter.build_policy(toy_meta(), {"tiny": True, "add_image_special_tokens": special_tokens})


def _area_pool(x: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    b, h, w = x.shape
    return x.reshape(b, rows, h // rows, cols, w // cols).mean(dim=(2, 4)).reshape(b, -1)


def test_pixel_shuffle_keeps_raster_order_of_the_grid() -> None:
    adapter, policy = _policy()
    connector = policy.model.vlm_with_expert.get_vlm_model().connector
    side_patches, s = 8, connector.scale_factor
    x = torch.arange(side_patches**2, dtype=torch.float32).view(1, -1, 1).expand(1, -1, 3).contiguous()
    out = connector.pixel_shuffle(x, s)  # [1, tokens, 3 * s * s]
    side = adapter.tokens_per_side(policy)
    assert out.shape[1] == side * side
    for r in range(side):
        for c in range(side):
            want = {(s * r + i) * side_patches + s * c + j for i in range(s) for j in range(s)}
            assert set(out[0, r * side + c].long().tolist()) == want


def test_grid_offsets_and_sizes_come_from_the_config() -> None:
    adapter, policy = _policy()
    batch = {k: torch.zeros(1, 3, 48, 48) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    assert [(v.camera, v.offset, v.rows, v.cols) for v in grid.views] == [(CAMERAS[0], 0, 4, 4), (CAMERAS[1], 16, 4, 4)]
    only_wrist = adapter.token_grid(policy, {CAMERAS[1]: batch[CAMERAS[1]]})
    assert [(v.camera, v.offset) for v in only_wrist.views] == [(CAMERAS[1], 0)]
    a2, p2 = _policy(True)  # <fake><global> image <fake> around every camera
    assert [v.offset for v in a2.token_grid(p2, batch).views] == [2, 2 + 16 + 1 + 2]
    emb, _, _ = p2.model.embed_prefix(*p2.prepare_images(batch), torch.zeros(1, 3, dtype=torch.long),
                                      torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 8))
    assert emb.shape[1] == 2 * (2 + 16 + 1) + 3 + 1  # cameras, language, state


def test_pooled_mask_is_zero_on_left_top_padding_like_the_policys_own_fit() -> None:
    adapter, policy = _policy()
    h, w = 40, 64  # wider than tall: resize_with_pad pads 24 rows at the top
    batch = {k: torch.ones(2, 3, h, w) for k in CAMERAS}
    grid = adapter.token_grid(policy, batch)
    images, _ = policy.prepare_images(batch)  # the policy's own resize_with_pad, then [-1, 1]
    content = torch.cat([_area_pool((img[:, 0] + 1) / 2, 4, 4) for img in images], dim=1)
    pooled = pool_mask_to_grid({k: torch.ones(2, h, w) for k in CAMERAS}, grid)
    assert torch.allclose(pooled, content, atol=1e-6)
    assert torch.all(pooled[:, 0:4] == 0) and torch.all(pooled[:, 16:20] == 0)  # top token row is all pad
    assert torch.all(pooled[:, 8:16] == 1)
    # A mask on the image's top-left corner lands below the padding (bottom-right placement of content).
    m = torch.zeros(2, h, w)
    m[:, :8, :16] = 1
    pooled = pool_mask_to_grid({CAMERAS[0]: m, CAMERAS[1]: m}, grid)
    assert pooled[0, 4] > 0 and float(pooled[0, :4].sum()) == 0
