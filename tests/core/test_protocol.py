import pytest
import torch

from afp.protocol import ImageFit, TokenGrid, ViewGrid, check_attention


def test_key_indices_raster_and_concatenated():
    g = TokenGrid((ViewGrid("a", 1, 2, 3), ViewGrid("b", 7, 2, 2)))
    assert g.n_tokens == 10
    assert g.key_indices().tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    assert [s.start for s in g.slices()] == [0, 6]


def test_packed_subrectangles_use_row_stride():
    # Motus-style 12x10 grid: head camera rows 0-7, two wrist cameras rows 8-11, cols 0-4 and 5-9.
    head = ViewGrid("head", 0, 8, 10)
    left = ViewGrid("left", 8 * 10, 4, 5, row_stride=10)
    right = ViewGrid("right", 8 * 10 + 5, 4, 5, row_stride=10)
    g = TokenGrid((head, left, right))
    idx = g.key_indices()
    assert sorted(idx.tolist()) == list(range(120))
    assert left.key_indices()[:6].tolist() == [80, 81, 82, 83, 84, 90]


def test_overlapping_views_are_refused():
    with pytest.raises(ValueError, match="overlap"):
        TokenGrid((ViewGrid("a", 0, 2, 2), ViewGrid("b", 3, 2, 2)))
    with pytest.raises(ValueError, match="duplicate"):
        TokenGrid((ViewGrid("a", 0, 1, 1), ViewGrid("a", 5, 1, 1)))
    with pytest.raises(ValueError, match="at least one"):
        TokenGrid(())


@pytest.mark.parametrize(
    "fit,shape,expected",
    [
        (ImageFit(), (30, 40), (30, 40, 0, 0, 30, 40)),
        (ImageFit(64, 64, "stretch"), (30, 40), (64, 64, 0, 0, 64, 64)),
        (ImageFit(64, 64, "keep_aspect", "left_top"), (32, 64), (64, 64, 32, 0, 32, 64)),
        (ImageFit(64, 64, "keep_aspect", "centre"), (32, 64), (64, 64, 16, 0, 32, 64)),
        (ImageFit(64, 64, "keep_aspect", "centre"), (64, 32), (64, 64, 0, 16, 64, 32)),
    ],
)
def test_image_fit_boxes(fit, shape, expected):
    assert fit.fitted_box(*shape) == expected


def test_check_attention_names_the_grid():
    g = TokenGrid((ViewGrid("top", 0, 2, 2),))
    check_attention(torch.ones(3, 4), g)
    with pytest.raises(ValueError, match="top: 2x2"):
        check_attention(torch.ones(3, 5), g)


def test_adapter_info_accepts_protocol_v1_dicts_and_keeps_odd_fields_in_extra():
    from afp.protocol import AdapterInfo, adapter_info

    class V1:
        name = "old"

        def describe(self, policy=None):
            return {"policy": "pkg.Policy", "tiny": "build with tiny=true", "tokens_per_camera": 256, "layers": [0, 1]}

    info = adapter_info(V1())
    assert isinstance(info, AdapterInfo) and info.protocol_version == 1 and info.policy_class == "pkg.Policy"
    assert info.extra == {"policy": "pkg.Policy", "tiny": "build with tiny=true", "tokens_per_camera": 256,
                          "layers": [0, 1]}
    assert info.tiny is None and info.checkpoint_format == "unknown"
